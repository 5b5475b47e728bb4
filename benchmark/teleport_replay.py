"""The fixed-replay test (issue 11): does the translation loss's weight collapse a teleporter's mixture components, or
the route the policy took (how often, and from where, its replay holds that teleporter)?

Online, the two are tangled: a run with another --beta-trans also acts differently, so its replay differs. Here the
data is held fixed. The world model + translator of a finished teleporter run is trained again from scratch on that
run's own replay (the replay.npz it saved), the replay growing as it grew online: update u sees the episodes that had
ended by its env step, as update u of the online run did, with the run's settings and seed except the weights given
(``--beta-trans``). The replay's generator is advanced past the prefill's random actions, so every update draws the
online run's very batch and windows; only torch's draws (latent samples, dropout) differ, as the online run also
spent them on acting and imagining. So a model retrained at the run's own weight is the control: how far it lands
from the online model is what chance alone moves. The actor-critic is left out: it never trains the world model (its
losses stay in imagination, its features detached), only chooses the data, and the data is fixed here. A run that
was interrupted and resumed cannot be replayed exactly (the episode cut at the checkpoint arrived one update late).

Each model, and the run's own online one beside them, is then scored where the collapse shows, with the diagnosis's
own measures (``teleport_diagnosis.py``): for each teleporter, at the uses in the replay, the KL from each landing's
posterior to the component that fits it best (~1 nat where a component is that landing, ~10 where every component
is a mix) and the prior weight nearest it (``landing_fit``); and one imagined step in front of it, the share of the
prior's samples typical of a true outcome (``coherence``, perfect prior 0.95).

Writes benchmark/results/teleport_replay[-TAG].{json,md}; the models go in runs/benchmark-teleport-replay[-TAG]/, and a
finished one is reused, so two processes (OMP_NUM_THREADS=1 each) can train disjoint parts and a last call collects
all.
Run from the repository root after benchmark/teleport.py:
    python benchmark/teleport_replay.py RUN_DIR [RUN_DIR ...] [--beta-trans 10 1] [--tag TAG] [--collect]
"""

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import somniloquy as S  # noqa: E402
from teleport_diagnosis import OUT, coherence, before_teleporter, landing_fit, landing_views  # noqa: E402


def arrival_schedule(is_first, cfg):
    """How the replay grew online (a run never resumed): for each update u = 1 .. total, the number of the replay's
    episodes that had ended by its env step (prefill // train_every + u) * train_every (``train``: an update is due at
    every train_every-th env step, after that step's episode, if it ended, went in). An episode of n rows took n - 1
    env steps (row 0 is its x_0); the prefill's last episode was cut at the prefill, and the episode in progress at
    the end is not in the replay. is_first (N,) the replay's flags. Returns each update's env step and episode count,
    (total,) each."""
    starts = np.flatnonzero(is_first)  # (E,)
    ended_at = np.cumsum(np.diff(np.append(starts, len(is_first))) - 1)  # (E,) env step each episode ended at
    if not (len(is_first) and is_first[0] and cfg.prefill in ended_at and ended_at[-1] <= cfg.env_steps):
        raise ValueError(f"this replay is not one of a run with --prefill {cfg.prefill} --env-steps {cfg.env_steps}")
    total = cfg.env_steps // cfg.train_every - cfg.prefill // cfg.train_every
    due = (cfg.prefill // cfg.train_every + np.arange(1, total + 1)) * cfg.train_every  # (total,) env steps
    return due, np.searchsorted(ended_at, due, side="right")


def retrain(replay, cfg, path, draw_seed=None):
    """Algorithm 1's world-model + translator updates (lines 9-20) on a fixed replay, grown as it grew online; the
    model saved at ``path`` as a run's final checkpoint (without an actor), with its final losses and time.
    ``draw_seed``: reseed torch once the model is built, so that only its draws (latent samples, dropout) change, not
    the initial weights nor the batches. Returns (model, checkpoint)."""
    spec, env = S.ENVS["teleport"], envs.make_env("teleport")
    torch.manual_seed(cfg.seed)
    wm, rng, buffer = S.make_world_model(spec, env, cfg), np.random.default_rng(cfg.seed), S.Replay()
    if draw_seed is not None:
        torch.manual_seed(draw_seed)
    for _ in range(cfg.prefill):  # the prefill's actions, drawn one at a time as explore drew them
        rng.integers(env.action_space.n)
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.wm_lr, eps=1e-8, fused=True)
    starts = np.append(np.flatnonzero(replay["is_first"]), len(replay["is_first"]))  # (E+1,)
    added, start, losses = 0, time.time(), []
    due, arrivals = arrival_schedule(replay["is_first"], cfg)
    for env_step, arrived in tqdm(zip(due, arrivals), total=len(due), desc=os.path.basename(os.path.dirname(path)),
                                  unit="upd"):
        for e in range(added, arrived):
            buffer.add_episode({k: v[starts[e]:starts[e + 1]] for k, v in replay.items()})
        added = arrived
        metrics, _, _ = S.train_step(wm, opt, buffer, spec.narrate, cfg, rng, S.relaxation(cfg, int(env_step)))
        losses.append({k: float(metrics[k].detach()) for k in ("loss/pred", "loss/dyn", "loss/trans")})
    seconds = time.time() - start
    final = {k: round(float(np.mean([row[k] for row in losses[-50:]])), 3) for k in losses[-1]}  # last 50 updates
    ckpt = {"settings": {k: getattr(cfg, k) for k in S.ONLINE_KEYS}, "state_dict": wm.state_dict(),
            "vocab": wm.vocab.words, "losses": final, "train_s": round(seconds), "threads": torch.get_num_threads()}
    S.save_atomic(ckpt, path)
    return wm.eval().requires_grad_(False), ckpt


@torch.no_grad()
def collapse(wm, replay, plans=600):
    """Where each teleporter's components stand: its replay uses' component fit, and one imagined step's typical
    share. Returns {teleporter: {...}}."""
    env = envs.make_env("teleport")
    torch.manual_seed(0)
    fit, out = landing_fit(env, wm, None, replay), {}
    for name in envs.TELEPORTERS:
        f, _ = before_teleporter(env, wm, 5, name)
        c = coherence(wm, f, 2, landing_views(env, name), plans)
        out[name] = {**fit[name]["replay"], "typical": c["typical"], "typical_per_outcome": c["typical_per_outcome"]}
    return out


def label(row):
    return row["model"] + ("" if row.get("draw_seed") is None else f", torch's draws seeded {row['draw_seed']}")


def load(path):
    wm, ckpt, cfg = S.load_world_model(path, S.parse_config(["--env", "teleport"]), S.ENVS["teleport"], adopt=True,
                                       keys=S.ONLINE_KEYS)
    return wm.eval().requires_grad_(False), ckpt, cfg


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", help="finished teleporter runs, each with its somniloquy.pt and "
                        "replay.npz (benchmark/teleport.py keeps both)")
    parser.add_argument("--beta-trans", type=float, nargs="+", default=[10.0, 1.0],
                        help="translation weights to train with on each run's replay")
    parser.add_argument("--draw-seeds", type=int, nargs="+", default=[None], help="torch's seed once each model is "
                        "built (its latent samples and dropout; the same initial weights and batches): several give "
                        "how far chance alone moves a model (default: the run's own, as online)")
    parser.add_argument("--tag", default="", help="its own models and result files")
    parser.add_argument("--collect", action="store_true", help="train nothing: score the models already trained and "
                        "write the results (a model not yet trained is an error)")
    args = parser.parse_args()
    args.run_dirs = list(dict.fromkeys(args.run_dirs))  # each run once
    missing = [f"{d}/{f}" for d in args.run_dirs for f in ("somniloquy.pt", "replay.npz")
               if not os.path.isfile(os.path.join(d, f))]
    if missing:
        parser.error("no such file: " + ", ".join(missing) + " (a run of benchmark/teleport.py saves both)")
    name = "teleport_replay" + (f"-{args.tag}" if args.tag else "")
    root = os.path.join("runs", "benchmark-" + name.replace("_", "-"))
    jobs = [(d, b, draws, os.path.join(root, f"{os.path.basename(os.path.dirname(os.path.abspath(d)))}-"
                                             f"{os.path.basename(os.path.abspath(d))}-btrans{b:g}"
                                             + ("" if draws is None else f"-draws{draws}"), "somniloquy.pt"))
            for d in args.run_dirs for b in args.beta_trans for draws in args.draw_seeds]  # the model's checkpoint last
    if args.collect:
        absent = [path for *_, path in jobs if not os.path.isfile(path)]
        if absent:
            parser.error("--collect: not trained yet: " + ", ".join(absent))
    runs = {}  # every input checked before anything trains
    for run_dir in args.run_dirs:
        try:
            online, _, cfg = load(os.path.join(run_dir, "somniloquy.pt"))
            replay = dict(np.load(os.path.join(run_dir, "replay.npz")))
            arrival_schedule(replay["is_first"], cfg)
        except (S.CheckpointMismatch, ValueError, KeyError) as e:
            parser.error(f"{run_dir}: {e}")
        runs[run_dir] = online, cfg, replay
    for d, beta, _, path in jobs:  # a model kept from an earlier call must be the one this call asks for
        if os.path.isfile(path):
            diff = S.settings_diff(S.read_checkpoint(path, "cpu")["settings"],
                                   dataclasses.replace(runs[d][1], beta_trans=beta), S.ONLINE_KEYS)
            if diff:
                parser.error(f"{path} was trained with other settings ({', '.join(diff)}): remove it or pass --tag")
    results = []
    for run_dir, (online, cfg, replay) in runs.items():
        rows = [{"model": "online", "beta_trans": cfg.beta_trans, "collapse": collapse(online, replay)}]
        for d, beta, draws, path in jobs:
            if d != run_dir:
                continue
            if os.path.isfile(path):
                wm, saved, _ = load(path)
            else:
                os.makedirs(os.path.dirname(path), exist_ok=True)
                wm, saved = retrain(replay, dataclasses.replace(cfg, beta_trans=beta), path, draws)
            rows.append({"model": "fixed replay", "beta_trans": beta, "draw_seed": draws, "path": path,
                         **{k: saved[k] for k in ("losses", "train_s", "threads")}, "collapse": collapse(wm, replay)})
        results.append({"run_dir": run_dir, "seed": cfg.seed, "rows": rows})
    os.makedirs(OUT, exist_ok=True)
    json.dump(results, open(os.path.join(OUT, name + ".json"), "w"), indent=2)
    lines = ["# The fixed-replay test: the translation weight or the route?", "",
             "Each run's world model + translator trained again from scratch on the run's own replay, grown as it grew "
             "online, with the translation weight beta_trans given. Per teleporter: its uses in the replay; at them "
             "the KL from each landing's posterior to the best-fitting component (nats: ~1 a component is that landing, "
             "~10 every component is a mix) and the prior weight nearest each landing; one imagined step in front of "
             "it, the share of prior samples typical of a true outcome (perfect prior 0.95).", "",
             "| replay of | model | beta_trans | teleporter | uses | best component's KL | its weight | typical (per "
             "outcome) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for row in r["rows"]:
            for t, c in row["collapse"].items():
                lines.append(f"| {r['run_dir']} | {label(row)} | {row['beta_trans']:g} | {t} | {c['uses']} | "
                             + (f"{', '.join(f'{k:.1f}' for k in c['best_component_kl'])} | "
                                f"{', '.join(f'{w:.2f}' for w in c['component_weight'])} | " if c["uses"] else " | | ")
                             + f"{c['typical']:.3f} ("
                             + ", ".join(f"{k} {v:.3f}" for k, v in c["typical_per_outcome"].items()) + ") |")
    lines += ["", "| replay of | model, beta_trans | final losses (mean of the last 50 updates) | training s | threads |",
              "| --- | --- | --- | --- | --- |"]
    for r in results:
        for row in r["rows"][1:]:
            lines.append(f"| {r['run_dir']} | {label(row)}, {row['beta_trans']:g} | "
                         + ", ".join(f"{k} {v:.3f}" for k, v in row["losses"].items())
                         + f" | {row['train_s']} | {row['threads']} |")
    open(os.path.join(OUT, name + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
