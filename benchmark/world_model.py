"""Benchmark of the world-model phase (issue: DreamerV3 + translator on BabyAI, Algorithm 1).

Measures, on this machine:
  1. env steps/s of the BabyAI wrapper under a uniform-random policy;
  2. the default command ``python somniloquy.py --env babyai`` from nothing: wall time, peak memory,
     world-model updates/s, and its translation report (exact match and BLEU-4, posterior and prior);
  3. the time of one world-model update (translator included, B16 x T64) at the paper authors' small
     configuration: deter 256, hidden 128, 32 x 48 latents, translator d_model 256 / 2 heads / 2+2 layers /
     feed-forward 256 / up to 200 tokens, on a 10x10x3 symbolic grid: median and spread of 25 timed updates after 3
     of warm-up. Beside it, as context and not measured by this script, the authors' own code at that configuration
     (AUTHORS below: timed on this project's development machine, a 2-core Intel Xeon model 167, before
     this project's speed work); a ratio is only side by side in benchmark/update_speed.py (Crafter).

  4. with --layouts L ...: 2 in each of those layouts (``--layout-seed L``), its exact match by window length, the
     windows it missed, then the layout's first goal with the world model reused (real success, wall time).

Writes benchmark/results/world_model.json and .md. Run from the repository root:
    python benchmark/world_model.py            # about 12 minutes on 2 CPU cores
    python benchmark/world_model.py --skip-run # only 1 and 3; 2 and 4 are kept from the last full run
    python benchmark/world_model.py --skip-run --layouts 1 2 3   # 4 in three more layouts (~15 min each)
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import narrators  # noqa: E402
import somniloquy as S  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import online_runs  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
AUTHORS = {"median_s": 1.98, "range_s": (1.83, 2.22),
           "source": "their code at this configuration, three runs of 25 timed updates on the development "
                     "machine (2-core Intel Xeon model 167), not rerun here"}


def env_steps_per_s(steps=20_000):
    env, rng = envs.make_env("babyai"), np.random.default_rng(0)
    env.reset()
    t = time.perf_counter()
    for _ in range(steps):
        if env.step(int(rng.integers(3)))[3]:
            env.reset()
    return steps / (time.perf_counter() - t)


def default_run(run_dir, flags=()):
    cmd = [sys.executable, "somniloquy.py", "--env", "babyai", *flags, "--run-dir", run_dir, "--retrain"]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # Linux reports KiB (the largest child)
    report = json.load(open(os.path.join(run_dir, "wm_report.json")))
    keys = ("exact_match", "bleu4", "exact_match_by_length", "errors")
    return {"command": " ".join(["python somniloquy.py --env babyai", *flags]), "wall_s": round(wall, 1),
            "peak_memory_mb": round(peak_mb), **{k: report[k] for k in ("explore_s", "train_s", "updates_per_s")},
            "windows": report["windows"], **{kind: {k: report[kind][k] for k in keys if k in report[kind]}
                                             for kind in ("posterior", "prior")}}


def layout_run(layout):
    """The world model of one layout, as a new user trains it, then its first goal with the model reused."""
    run_dir = os.path.join("runs", f"benchmark-babyai-layout{layout}")
    flags = ["--layout-seed", str(layout)]
    result = {"layout": layout, **default_run(run_dir, flags)}
    goal = narrators.babyai_goals(envs.make_env("babyai", layout_seed=layout).objects())[0]
    t = time.perf_counter()
    subprocess.run([sys.executable, "somniloquy.py", "--env", "babyai", *flags, "--goal", goal, "--run-dir", run_dir],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    report = json.load(open(os.path.join(run_dir, f"policy-{goal.replace(' ', '_')}-translation", "report.json")))
    return {**result, "goal": goal, "goal_wall_s": round(time.perf_counter() - t, 1),
            **{k: report[k] for k in ("real_success", "episodes", "first_full_success_update", "plan_bleu4")}}


def by_length(kind):
    return ", ".join(f"{k} {100 * v:.0f}%" for k, v in kind.get("exact_match_by_length", {}).items())


def authors_config_update(repeats=25):
    """One full world-model update (forward, backward, Adam) at the authors' small configuration."""
    torch.manual_seed(0)
    cfg = S.parse_config(["--deter", "256", "--hidden", "128", "--stoch", "32", "--classes", "48",
                          "--d-model", "256", "--heads", "2", "--enc-layers", "2", "--dec-layers", "2",
                          "--ff", "256", "--max-tokens", "200"])
    obs_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (10, 10, 3), np.uint8),
                                 "direction": gym.spaces.Discrete(4)})
    wm = S.WorldModel((S.GridEncoder, S.GridDecoder), obs_space, 3, narrators.BABYAI_VOCAB, cfg)
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.wm_lr, eps=1e-8, fused=True)  # as Run's
    # real BabyAI actions, resets and narrations, each observation replaced by a random 10x10 symbolic grid
    # (the content does not change the cost); the step timed is the one training runs
    rng = np.random.default_rng(0)
    replay = S.Replay()
    for ep in S.explore(envs.make_env("babyai"), 5000, rng, rewarded=False, desc="data"):
        ep["image"] = np.stack([rng.integers(0, n, (len(ep["image"]), 10, 10), dtype=np.uint8)
                                for n in S.GRID_CHANNELS], -1)
        replay.add_episode(ep)

    def update():
        S.train_step(wm, opt, replay, narrators.narrate_babyai, cfg, rng)

    for _ in range(3):
        update()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        update()
        times.append(time.perf_counter() - t)
    return {"update_s_median": round(float(np.median(times)), 3),
            "update_s_p25_p75": [round(float(q), 3) for q in np.percentile(times, [25, 75])],
            "update_s_min_max": [round(min(times), 3), round(max(times), 3)], "repeats": repeats,
            "authors_anchor": AUTHORS, "params": sum(p.numel() for p in wm.parameters())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skip-run", action="store_true", help="skip the full default run")
    parser.add_argument("--layouts", type=int, nargs="*", default=[], help="more layout seeds to train and report")
    args = parser.parse_args()
    os.makedirs(OUT, exist_ok=True)
    machine = online_runs.machine()
    results = {"machine": machine, "torch_threads": torch.get_num_threads(),
               "env_steps_per_s": round(env_steps_per_s())}
    print(results)
    results["authors_config"] = authors_config_update()
    print(results["authors_config"])
    previous = os.path.join(OUT, "world_model.json")
    if not args.skip_run:
        results["default_run"] = default_run(os.path.join("runs", "benchmark-babyai"))
        print(results["default_run"])
    elif os.path.exists(previous) and "default_run" in json.load(open(previous)):
        results["default_run"] = json.load(open(previous))["default_run"]  # kept from the last full run
    kept = json.load(open(previous)).get("layouts", {}) if os.path.exists(previous) else {}
    results["layouts"] = {**kept, **{str(layout): layout_run(layout) for layout in args.layouts}}
    json.dump(results, open(os.path.join(OUT, "world_model.json"), "w"), indent=2)
    a = results["authors_config"]
    lines = [f"# World-model phase on BabyAI ({machine})", "",
             f"- env steps/s (uniform random): {results['env_steps_per_s']}",
             f"- authors' configuration, one world-model update B16 x T64 incl. translator: median "
             f"{a['update_s_median']} s, p25-p75 {a['update_s_p25_p75'][0]}-{a['update_s_p25_p75'][1]} s, min-max "
             f"{a['update_s_min_max'][0]}-{a['update_s_min_max'][1]} s ({a['repeats']} timed after 3 of warm-up). "
             f"Context, not side by side: their code {AUTHORS['range_s'][0]}-{AUTHORS['range_s'][1]} s (median "
             f"{AUTHORS['median_s']} s; {AUTHORS['source']}), about {AUTHORS['median_s'] / a['update_s_median']:.1f}x "
             "our median of this run"]
    if "default_run" in results:
        r = results["default_run"]
        lines += [f"- `{r['command']}`: {r['wall_s']} s wall, peak memory {r['peak_memory_mb']} MB, "
                  f"exploration {r['explore_s']} s, training {r['train_s']} s ({r['updates_per_s']} updates/s)",
                  f"- posterior latents: exact match {100 * r['posterior']['exact_match']:.1f}%, "
                  f"BLEU-4 {r['posterior']['bleu4']:.3f} on {r['windows']} held-out windows",
                  f"- prior latents (open loop): exact match {100 * r['prior']['exact_match']:.1f}%, "
                  f"BLEU-4 {r['prior']['bleu4']:.3f}"]
    if results["layouts"]:
        lines += ["", "## Other layouts (`--layouts`)", "",
                  "| layout | posterior exact (by window length) | prior exact (by window length) | goal "
                  "| real success | first 10/10 at update | world model wall time | goal wall time |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in results["layouts"].values():
            post, prior = r["posterior"], r["prior"]
            lines.append(f"| {r['layout']} | {100 * post['exact_match']:.1f}% ({by_length(post)}) | "
                         f"{100 * prior['exact_match']:.1f}% ({by_length(prior)}) | {r['goal']} | "
                         f"{r['real_success']}/{r['episodes']} | {r['first_full_success_update']} | {r['wall_s']} s | "
                         f"{r['goal_wall_s']} s |")
        for r in results["layouts"].values():
            lines += ["", f"Layout {r['layout']}, imagined (prior) windows translated wrong (the report's first 8):"]
            lines += [f"- {e['length']} steps: said \"{e['translation']}\", narrated \"{e['narration']}\""
                      for e in r["prior"].get("errors", [])[:8]]
    open(os.path.join(OUT, "world_model.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
