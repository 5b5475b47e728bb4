"""This code's update beside an earlier commit's, timed one after the other on one machine.

The earlier commit is checked out in a temporary git worktree; each side runs in its own process, imports its own
``somniloquy.py``, builds its own run (the same configuration and prefill, from the same seed) and times
``--repeats`` updates after ``--warmup`` untimed ones. The sides alternate for ``--rounds`` rounds, so a drift of
the machine's speed reaches both. Measured:
  teleport   one online update: world model + translator, then the actor-critic from every replayed state
             (``train_step`` then ``actor_critic_from_replay``, as train() runs them; the teleporter's defaults)
  babyai     one world-model + translator update (``train_step``, BabyAI's default settings)

Writes benchmark/results/speedup.{json,md}. Run from the repository root, alone on the machine:
    python benchmark/speedup.py [--base dafd7ac] [--envs teleport babyai] [--repeats 13] [--rounds 2]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmark"))
from online_runs import machine  # noqa: E402

OUT = os.path.join(ROOT, "benchmark", "results")
TIMER = """
import json, sys, tempfile, time
import torch
torch.set_num_threads({threads})
sys.path.insert(0, {code!r})
import somniloquy as S
cfg = S.parse_config(["--env", {env!r}, "--explore-steps", "5000"])
run = S.Run(cfg, S.ENVS[{env!r}], tempfile.mkdtemp())
def update():  # an update of train(): world model + translator, online then the actor-critic
    _, feat, is_terminal = S.train_step(run.wm, run.opt, run.replay, run.spec.narrate, cfg, run.rng)
    if run.ac is not None:
        S.actor_critic_from_replay(run.wm, run.ac, feat, is_terminal, cfg.horizon)
times = []
for i in range({warmup} + {repeats}):
    t = time.perf_counter()
    update()
    if i >= {warmup}:
        times.append(time.perf_counter() - t)
print("TIMES", json.dumps(times))
"""


def time_side(code, env, warmup, repeats, threads):
    script = TIMER.format(code=code, env=env, warmup=warmup, repeats=repeats, threads=threads)
    out = subprocess.run([sys.executable, "-c", script], cwd=tempfile.mkdtemp(), capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.split("TIMES", 1)[1])


def spread(times):
    return {"median": float(np.median(times)), "p25": float(np.percentile(times, 25)),
            "p75": float(np.percentile(times, 75)), "min": float(min(times)), "max": float(max(times)),
            "n": len(times)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="dafd7ac", help="the earlier commit (default: main before the update was sped up)")
    parser.add_argument("--envs", nargs="+", default=["teleport", "babyai"], choices=["teleport", "babyai"])
    parser.add_argument("--repeats", type=int, default=13, help="timed updates per side and round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    base_dir = tempfile.mkdtemp(prefix="somniloquy-base-")
    subprocess.run(["git", "worktree", "add", "--detach", base_dir, args.base], cwd=ROOT, check=True,
                   capture_output=True)
    results = []
    try:
        for env in args.envs:
            times = {"base": [], "this": []}
            for r in range(args.rounds):
                for side, code in (("base", base_dir), ("this", ROOT)):
                    times[side] += time_side(code, env, args.warmup, args.repeats, args.threads)
                    print(f"{env} round {r + 1} {side}: median {np.median(times[side]):.3f} s", flush=True)
            results.append({"env": env, "base": spread(times["base"]), "this": spread(times["this"]),
                            "speedup": float(np.median(times["base"]) / np.median(times["this"]))})
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", base_dir], cwd=ROOT, capture_output=True)
    json.dump({"machine": machine(), "base": args.base, "this": head, "results": results},
              open(os.path.join(OUT, "speedup.json"), "w"), indent=2)
    what = {"teleport": "one online update (world model + translator + actor-critic), teleporter defaults",
            "babyai": "one world-model + translator update, BabyAI defaults"}
    lines = [f"# This code's update beside commit {args.base}'s ({machine()})", "",
             f"`python benchmark/speedup.py --base {args.base} --repeats {args.repeats} --rounds {args.rounds}` "
             f"(this code: {head}, uncommitted changes included): {args.warmup} untimed updates, then "
             f"{args.repeats} timed, per side and round; the sides alternate, {args.threads} threads.", "",
             "| what | code | median | p25 - p75 | min - max | timed updates |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for side, label in (("base", args.base), ("this", "this code")):
            t = r[side]
            lines.append(f"| {what[r['env']]} | {label} | {t['median']:.3f} s | {t['p25']:.3f} - {t['p75']:.3f} s | "
                         f"{t['min']:.3f} - {t['max']:.3f} s | {t['n']} |")
    lines += [""] + [f"- {r['env']}: **{r['speedup']:.2f}x** (median over median)" for r in results] + [""]
    open(os.path.join(OUT, "speedup.md"), "w").write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
