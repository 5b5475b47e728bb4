"""Where an update spends its time: world model + translator, then the actor-critic; and Algorithm 2's
policy update inside a frozen BabyAI world model.

For each environment's default configuration, after a prefill of uniform-random steps (BabyAI: 5,000 steps of
exploration), ``--repeats`` updates (after ``--warmup``) are split into phases with wall-clock timers, the same steps
as an update of train(), ``train_step`` then ``actor_critic_from_replay`` (BabyAI's world model has no actor-critic:
its update ends with the optimiser):
  data        replay sample, translation windows, their narrations, tensors (train_step before the loss)
  forward     world_model_loss, split further into encoder, RSSM posterior scan, decoder likelihood,
              reward / continue heads, translator (the rest: KL, gathering windows, glue)
  backward    loss.backward()
  optimiser   gradient clipping and Adam
  imagine     the actor-critic's rollouts from every replayed posterior state (RSSM prior, actor)
  ac update   the actor-critic's losses, backward and steps
and one update more runs under torch.profiler for the operators that cost most (self CPU time). Python
overhead shows as the gap between wall time and the operators' total.

With ``--policy WORLD_MODEL`` (a trained BabyAI world_model.pt; its decoding lengths depend on the training) the
policy phase of ``python somniloquy.py --env babyai --goal GOAL`` is profiled the same way, one update of
``policy_phase`` split into:
  start state   the posterior of the start state, 64 samples of z_0
  imagine       64 imagined plans of 31 steps with the policy (Algorithm 2 line 3)
  reward        the language reward: greedy translation of every prefix of every plan (lines 4-13)
  ac update     the actor-critic's losses, backward and steps (line 14)
  evaluate      one real-environment evaluation (10 episodes), made every 25 updates: its time / 25
and the phase's whole time projected for its 500 updates.

Writes benchmark/results/update_profile.{json,md}. Run from the repository root, alone on the machine:
    python benchmark/update_profile.py [--envs babyai teleport crafter] [--policy WORLD_MODEL] [--repeats 10]
"""

import argparse
import collections
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import narrators  # noqa: E402
import somniloquy as S  # noqa: E402
from online_runs import machine  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
PARTS = {"encoder": "forward", "rssm": "observe", "decoder": "nll", "reward": "loss", "cont": "forward",
         "translator": "loss"}  # the world model's parts and the method world_model_loss calls on each


def timed_parts(wm, clock):
    """Wrap each part's method so that, while ``clock["in loss"]``, its time adds to ``clock[part]`` (the reward and
    continue heads also run in imagination, which is timed apart)."""
    for name, method in PARTS.items():
        part = getattr(wm, name)

        def timed(*args, _run=getattr(part, method), _name=name, **kw):
            t = time.perf_counter()
            out = _run(*args, **kw)
            if clock["in loss"]:
                clock[_name] += time.perf_counter() - t
            return out
        setattr(part, method, timed)


def one_update(run, clock):
    """An update of train() (train_step, then actor_critic_from_replay), each phase timed into ``clock``."""
    cfg, wm, rng = run.cfg, run.wm, run.rng
    t = time.perf_counter()
    chunk = run.replay.sample(cfg.batch, cfg.seq_len, rng)
    windows = S.cut_windows(chunk["is_first"], cfg.window, rng)
    if len(windows) > cfg.trans_windows:
        windows = windows[rng.choice(len(windows), cfg.trans_windows, replace=False)]
    tokens = torch.as_tensor(S.narrate_windows(run.spec.narrate, wm.vocab, chunk["narrator_state"], windows,
                                               cfg.max_tokens), device=cfg.device)
    batch = S.to_torch(chunk, wm.encoder.keys, cfg.device)
    clock["data"] += time.perf_counter() - t
    t, clock["in loss"] = time.perf_counter(), True
    loss, _, feat = S.world_model_loss(wm, batch, windows, tokens)
    clock["forward"] += time.perf_counter() - t
    clock["in loss"] = False
    t = time.perf_counter()
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    clock["backward"] += time.perf_counter() - t
    t = time.perf_counter()
    torch.nn.utils.clip_grad_norm_(wm.parameters(), 1000.0)
    run.opt.step()
    clock["optimiser"] += time.perf_counter() - t
    if run.ac is None:  # BabyAI: the world model is trained alone, reward-free
        return
    t = time.perf_counter()
    h, z = wm.rssm.split(feat.flatten(0, 1))
    with torch.no_grad(), S.mixed_precision(cfg):
        feats, actions = wm.rssm.imagine(h, z, cfg.horizon, run.ac.actor.sample)
        reward, cont = wm.reward.predict(feats), wm.continues(feats)
        cont[:, 0] = 1.0 - batch["is_terminal"].flatten().float()
    clock["imagine"] += time.perf_counter() - t
    t = time.perf_counter()
    run.ac.update(feats, actions, reward, cont)
    clock["ac update"] += time.perf_counter() - t


def profile(env, repeats, warmup, threads, flags=()):
    torch.set_num_threads(threads)
    cfg = S.parse_config(["--env", env, *(["--explore-steps", "5000"] if env == "babyai" else []), *flags])
    run = S.Run(cfg, S.ENVS[env], tempfile.mkdtemp())  # the prefill
    clock = collections.defaultdict(float)
    timed_parts(run.wm, clock)
    walls = []
    for i in range(warmup + repeats):
        if i == warmup:
            clock.clear()
        t = time.perf_counter()
        one_update(run, clock)
        if i >= warmup:
            walls.append(time.perf_counter() - t)
    per = {k: v / repeats for k, v in clock.items() if k != "in loss"}
    forward_parts = {k: per.pop(k, 0.0) for k in PARTS}
    forward_parts["rest of the loss"] = per["forward"] - sum(forward_parts.values())
    with torch.profiler.profile() as prof:
        one_update(run, collections.defaultdict(float))
    ops = prof.key_averages()
    total_ops = sum(e.self_cpu_time_total for e in ops) / 1e6
    top = sorted(ops, key=lambda e: e.self_cpu_time_total, reverse=True)[:12]
    return {"env": env, "threads": torch.get_num_threads(), "repeats": repeats,
            "update_s": {"median": float(np.median(walls)), "p25": float(np.percentile(walls, 25)),
                         "p75": float(np.percentile(walls, 75))},
            "phases_s": per, "forward_parts_s": forward_parts, "profiled_ops_s": total_ops,
            "top_ops": [{"op": e.key, "self_s": e.self_cpu_time_total / 1e6, "calls": e.count} for e in top]}


POLICY_PARTS = {"start state": "start_state", "reward": "translation_reward", "ac update": "update",
                "evaluate": "evaluate_policy", "final plans and figures": ("evaluate_plans", "plot_plans", "plot_curves")}


def profile_policy(world_model, goal, threads):
    """The whole policy phase of ``somniloquy.py --env babyai --goal GOAL --world-model WORLD_MODEL`` (500 updates,
    its evaluations and its final plans), each step's time summed by phase; the run's files go to a temporary copy."""
    torch.set_num_threads(threads)
    path = os.path.join(tempfile.mkdtemp(), "world_model.pt")
    shutil.copy(world_model, path)
    cfg = S.parse_config(["--env", "babyai", "--goal", goal, "--world-model", path])
    spec = S.ENVS["babyai"]
    wm, _, cfg = S.load_world_model(path, cfg, spec, adopt=True)
    wm.eval().requires_grad_(False)
    clock, saved = collections.defaultdict(float), {}

    def timed(owner, attr, phase):
        run = saved[(owner, attr)] = getattr(owner, attr)

        def wrapper(*args, **kw):  # only the outermost timed call counts (the final plans imagine too)
            if clock["in phase"]:
                return run(*args, **kw)
            t, clock["in phase"] = time.perf_counter(), True
            try:
                return run(*args, **kw)
            finally:
                clock[phase] += time.perf_counter() - t
                clock["in phase"] = False
        setattr(owner, attr, wrapper)

    for phase, names in POLICY_PARTS.items():
        for name in (names,) if isinstance(names, str) else names:
            timed(S.ActorCritic if name == "update" else S, name, phase)
    timed(wm.rssm, "imagine", "imagine")
    try:
        t = time.perf_counter()
        report = S.policy_phase(wm, cfg, spec, narrators.parse_babyai_goal(cfg.goal), path)
        total = time.perf_counter() - t
    finally:
        for (owner, attr), run in saved.items():
            setattr(owner, attr, run)
    clock.pop("in phase")
    clock["the rest"] = total - sum(clock.values())
    return {"world_model": world_model, "goal": goal, "threads": torch.get_num_threads(), "updates": cfg.policy_updates,
            "total_s": total, "phases_s": dict(clock), "real_success": report["real_success"],
            "first_full_success_update": report["first_full_success_update"]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["babyai", "teleport", "crafter"],
                        choices=["babyai", "teleport", "crafter"])
    parser.add_argument("--policy", metavar="WORLD_MODEL", help="also profile the policy phase in this BabyAI world "
                        "model (world_model.pt)")
    parser.add_argument("--goal", default="go to the blue ball", help="the policy phase's goal")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("flags", nargs="*", help="flags for somniloquy.py's configuration (after --)")
    args = parser.parse_args()
    policy = profile_policy(args.policy, args.goal, args.threads) if args.policy else None
    results = [profile(env, args.repeats, args.warmup, args.threads, args.flags) for env in args.envs]
    json.dump({"machine": machine(), "results": results, "policy": policy},
              open(os.path.join(OUT, "update_profile.json"), "w"), indent=2)
    flags = f" -- {' '.join(args.flags)}" if args.flags else ""
    flags = (f" --policy {args.policy} --goal '{args.goal}'" if args.policy else "") + flags
    lines = [f"# Where an online update spends its time ({machine()})", "",
             f"`python benchmark/update_profile.py --repeats {args.repeats} --threads {args.threads}{flags}`: each "
             "environment's configuration, mean seconds per update over the timed repeats (median wall time beside).",
             ""]
    for r in results:
        wall = r["update_s"]["median"]
        lines += [f"## {r['env']}: {wall:.3f} s per update (p25-p75 {r['update_s']['p25']:.3f}-"
                  f"{r['update_s']['p75']:.3f}), {r['threads']} threads", "", "| phase | s | share |",
                  "| --- | --- | --- |"]
        lines += [f"| {k} | {v:.3f} | {100 * v / wall:.0f}% |" for k, v in r["phases_s"].items()]
        lines += ["", "| forward, by part | s |", "| --- | --- |"]
        lines += [f"| {k} | {v:.3f} |" for k, v in r["forward_parts_s"].items()]
        lines += ["", f"Operators' total self time in one profiled update: {r['profiled_ops_s']:.3f} s (the rest "
                  "of the wall time is Python and the profiler's own cost).", "", "| operator | self s | calls |",
                  "| --- | --- | --- |"]
        lines += [f"| `{o['op']}` | {o['self_s']:.3f} | {o['calls']} |" for o in r["top_ops"]] + [""]
    if policy:
        wall = policy["total_s"]
        lines += [f"## babyai policy phase (Algorithm 2): {wall:.1f} s for {policy['updates']} updates, "
                  f"{policy['threads']} threads", "", f"`{policy['goal']}` in `{policy['world_model']}`: real success "
                  f"{policy['real_success']}/10 (first 10/10 at update {policy['first_full_success_update']}).", "",
                  "| phase | s | per update | share |", "| --- | --- | --- | --- |"]
        lines += [f"| {k} | {v:.1f} | {v / policy['updates']:.3f} | {100 * v / wall:.0f}% |"
                  for k, v in policy["phases_s"].items()] + [""]
    open(os.path.join(OUT, "update_profile.md"), "w").write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
