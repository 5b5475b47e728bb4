"""Benchmark of research questions 2 and 3 (paper Section 6.3.2, Figure 3): the stochastic teleporter.

Trains Somniloquy online with the command a user would run, for both settings of research question 3
(translation gradients into the world model, the default, and detached) and several seeds:
    python somniloquy.py --env teleport --seed S [--detach-translator] --run-dir runs/benchmark-teleport/...
and collects, from each run's metrics.jsonl, the mean TVD between the teleporter outcomes read from the
translations of sampled plans and the true probabilities, the TVD a perfect model would leave with as many
plans, the pooled TVD, and the evaluation return, against env steps.

Writes benchmark/results/teleport.{json,md,png}. Run from the repository root:
    python benchmark/teleport.py [--seeds 0 1] [--jobs 2] [-- extra flags for somniloquy.py]
--jobs 2 runs two trainings at once, one CPU thread each (their wall times then are not the default run's;
time the default run alone).
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import numpy as np
import torch

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
SETTINGS = {"gradients on": [], "detached": ["--detach-translator"]}


def launch(setting, seed, extra, threads):
    run_dir = os.path.join("runs", "benchmark-teleport", f"{setting.replace(' ', '-')}-seed{seed}")
    cmd = [sys.executable, "somniloquy.py", "--env", "teleport", "--seed", str(seed), "--retrain",
           "--run-dir", run_dir, *SETTINGS[setting], *extra]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)} if threads else None
    os.makedirs(run_dir, exist_ok=True)
    log = open(os.path.join(run_dir, "stdout.log"), "w")
    return {"setting": setting, "seed": seed, "run_dir": run_dir, "start": time.perf_counter(), "log": log,
            "proc": subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)}


def collect(job):
    job["proc"].wait()
    job["log"].close()
    if job["proc"].returncode != 0:
        raise SystemExit(f"{job['run_dir']} failed; see {job['run_dir']}/stdout.log")
    rows = [json.loads(line) for line in open(os.path.join(job["run_dir"], "metrics.jsonl"))]
    evals = [r for r in rows if "mean_tvd" in r]
    report = json.load(open(os.path.join(job["run_dir"], "report.json")))
    return {"setting": job["setting"], "seed": job["seed"], "wall_s": round(time.perf_counter() - job["start"], 1),
            "final": {k: evals[-1][k] for k in ("mean_tvd", "floor_tvd", "pooled_tvd", "pooled_floor_tvd",
                                                 "return", "success", "unreadable", "pooled_per_teleporter")},
            "plan_bleu4": report["plan_bleu4"],
            "curve": [{k: r[k] for k in ("env_steps", "mean_tvd", "floor_tvd", "pooled_tvd", "return")}
                      for r in evals]}


def mean_std(values):
    values = [v for v in values if v is not None]
    return (float(np.mean(values)), float(np.std(values))) if values else (float("nan"), float("nan"))


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.5))
    for setting in SETTINGS:
        runs = [r for r in results if r["setting"] == setting]
        if not runs:
            continue
        x = [p["env_steps"] for p in runs[0]["curve"]]
        for ax, key in ((left, "mean_tvd"), (right, "return")):
            stats = [mean_std([r["curve"][i][key] for r in runs]) for i in range(len(x))]
            m, s = np.array([a for a, _ in stats]), np.array([b for _, b in stats])
            line, = ax.plot(x, m, label=f"{setting} ({len(runs)} seeds)")
            ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2)
        floor = [mean_std([r["curve"][i]["floor_tvd"] for r in runs])[0] for i in range(len(x))]
        left.plot(x, floor, "--", color=line.get_color(), alpha=0.7, label=f"{setting}: perfect-model floor")
    left.set_xlabel("env steps"), left.set_ylabel("mean TVD"), left.set_ylim(0, 1), left.legend(fontsize=7)
    right.set_xlabel("env steps"), right.set_ylabel("evaluation return"), right.set_ylim(-0.05, 1.05)
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--jobs", type=int, default=1, help="trainings at once (each then gets 1 CPU thread)")
    parser.add_argument("extra", nargs="*", help="flags passed on to somniloquy.py (after --)")
    args = parser.parse_args()
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    os.makedirs(OUT, exist_ok=True)
    machine = f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}, torch {torch.__version__}"
    queue = [(setting, seed) for seed in args.seeds for setting in SETTINGS]
    threads = 1 if args.jobs > 1 else None
    results, running = [], []
    while queue or running:
        while queue and len(running) < args.jobs:
            running.append(launch(*queue.pop(0), args.extra, threads))
        job = running.pop(0)
        results.append(collect(job))
        r = results[-1]
        print(f"{r['setting']} seed {r['seed']}: final mean TVD {r['final']['mean_tvd']}, "
              f"return {r['final']['return']:.2f}, {r['wall_s']} s", flush=True)
        write(results, machine, args)  # after every run, so an interrupted benchmark leaves what it measured
    print(open(os.path.join(OUT, "teleport.md")).read())


def write(results, machine, args):
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    summary = {"machine": machine, "jobs": args.jobs, "extra_flags": args.extra,
               "peak_memory_mb_per_run": round(peak_mb), "results": results}
    json.dump(summary, open(os.path.join(OUT, "teleport.json"), "w"), indent=2)
    plot(results, os.path.join(OUT, "teleport.png"))
    lines = [f"# Research questions 2 and 3 on the stochastic teleporter ({machine})", "",
             f"Final evaluation of each run (15 episodes; 30 sampled plans of 15 steps from each start state). "
             f"Runs: {args.jobs} at a time; flags: `{' '.join(args.extra) or 'defaults'}`.", "",
             "| setting | seed | mean TVD | perfect-model floor | pooled TVD (floor) | unreadable | "
             "eval return | plan BLEU-4 | wall time |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for r in results:
        f = r["final"]
        lines.append(f"| {r['setting']} | {r['seed']} | {fmt(f['mean_tvd'])} | {fmt(f['floor_tvd'])} | "
                     f"{fmt(f['pooled_tvd'])} ({fmt(f['pooled_floor_tvd'])}) | {f['unreadable']:.3f} | "
                     f"{f['return']:.2f} | {r['plan_bleu4']:.2f} | {r['wall_s']:.0f} s |")
    for setting in SETTINGS:
        runs = [r["final"] for r in results if r["setting"] == setting]
        if runs:
            (t, ts), (ret, rs) = mean_std([f["mean_tvd"] for f in runs]), mean_std([f["return"] for f in runs])
            (p, ps) = mean_std([f["pooled_tvd"] for f in runs])
            lines.append(f"| **{setting}, mean ± std** | {len(runs)} seeds | {t:.3f} ± {ts:.3f} | | "
                         f"{p:.3f} ± {ps:.3f} | | {ret:.2f} ± {rs:.2f} | | |")
    lines += ["", f"- peak memory of a run: {round(peak_mb)} MB", "", "![curves](teleport.png)"]
    open(os.path.join(OUT, "teleport.md"), "w").write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
