"""Shared by the online benchmarks (teleport.py, crafter_plans.py): run somniloquy.py as a user would, a few runs at a
time, read back what each run wrote, and draw mean +- std curves per setting of research question 3."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import torch

SETTINGS = {"gradients on": [], "detached": ["--detach-translator"]}  # research question 3


def launch(setting, run_dir, args, threads=None):
    """Start ``python somniloquy.py ARGS --run-dir RUN_DIR`` (+ the setting's flag), its output in stdout.log."""
    cmd = [sys.executable, "somniloquy.py", *args, "--run-dir", run_dir, *SETTINGS[setting]]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)} if threads else None
    os.makedirs(run_dir, exist_ok=True)
    log = open(os.path.join(run_dir, "stdout.log"), "a")  # a reused run's rerun must not erase its training's log
    return {"setting": setting, "run_dir": run_dir, "start": time.perf_counter(), "log": log,
            "proc": subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)}


def finish(job):
    """Wait for a run; its evaluation rows, report.json, wall time, peak memory (of its own process, MB) and training
    time (from its checkpoint)."""
    _, status, usage = os.wait4(job["proc"].pid, 0)  # the rusage of this one child, where RUSAGE_CHILDREN has the max
    job["proc"].returncode, wall_s = os.waitstatus_to_exitcode(status), time.perf_counter() - job["start"]
    job["log"].close()
    if job["proc"].returncode != 0:
        raise SystemExit(f"{job['run_dir']} failed; see {job['run_dir']}/stdout.log")
    rows = [json.loads(line) for line in open(os.path.join(job["run_dir"], "metrics.jsonl"))]
    ckpt = torch.load(os.path.join(job["run_dir"], "somniloquy.pt"), map_location="cpu", weights_only=False)
    return {"evals": [r for r in rows if "return" in r], "report": json.load(open(os.path.join(job["run_dir"],
            "report.json"))), "wall_s": round(wall_s, 1), "peak_mb": round(usage.ru_maxrss / 1024),
            "timing": ckpt["timing"]}


def run_all(queue, jobs, on_result):
    """Run every (setting, run_dir, args) of ``queue``, ``jobs`` at a time (one CPU thread each when more than
    one), calling on_result(setting, run_dir, finished run) as each ends."""
    running = []
    while queue or running:
        while queue and len(running) < jobs:
            running.append(launch(*queue.pop(0), threads=1 if jobs > 1 else None))
        job = running.pop(0)
        on_result(job["setting"], job["run_dir"], finish(job))


def parse_args(parser, out):
    """The flags every online benchmark has (--jobs, the flags for somniloquy.py after --), parsed; ``out`` made."""
    parser.add_argument("--jobs", type=int, default=1, help="trainings at once (each then gets 1 CPU thread)")
    parser.add_argument("extra", nargs="*", help="flags passed on to somniloquy.py (after --)")
    args = parser.parse_args()
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    os.makedirs(out, exist_ok=True)
    return args


def combined(parser, args, out, prefix):
    """For --combine TAG ...: the finished benchmarks' result files out/PREFIX-TAG.json (runs made in other sessions
    or on other machines) by name, refused at once where one is missing or where --tag would overwrite one."""
    missing = [tag for tag in args.combine if not os.path.exists(os.path.join(out, f"{prefix}-{tag}.json"))]
    if missing:
        parser.error(f"--combine: no benchmark/results/{prefix}-TAG.json for {', '.join(missing)}")
    if args.extra or getattr(args, "reuse", False):
        parser.error("--combine trains nothing: it takes no --reuse and no flags for somniloquy.py")
    if args.tag in args.combine:
        parser.error(f"--combine: --tag {args.tag} would overwrite one of the results it combines")
    sources = {f"{prefix}-{tag}.json": json.load(open(os.path.join(out, f"{prefix}-{tag}.json"))) for tag in args.combine}
    for source in sources.values():  # runs with other flags (e.g. --prior-components 4) are another setting, not seeds
        flags = " ".join(source.get("extra_flags") or [])
        for r in source["results"]:
            r["setting"] += f", {flags}" if flags else ""
    return sources


def run_settings(runs, jobs, summarise, write, describe):
    """The benchmark loop: runs (setting, key, run_dir, somniloquy.py args), ``jobs`` at a time; as each ends, its
    summary summarise(setting, key, run) is kept, described in a line and everything so far written (an interrupted
    benchmark leaves what it measured)."""
    keys, results = {run_dir: key for _, key, run_dir, _ in runs}, []

    def on_result(setting, run_dir, run):
        results.append(summarise(setting, keys[run_dir], run))
        print(describe(results[-1]), flush=True)
        write(results)

    run_all([(setting, run_dir, args) for setting, _, run_dir, args in runs], jobs, on_result)
    return results


def settings_of(results):
    """The settings of ``results`` in order of first appearance (research question 3's, or those of --combine)."""
    return list(dict.fromkeys(r["setting"] for r in results))


def mean_std(values):
    values = [v for v in values if v is not None]
    return (float(np.mean(values)), float(np.std(values))) if values else (float("nan"), float("nan"))


def plot_settings(results, panels, path):
    """A panel per (metric, y label, y limits, dashed reference metric or None): each setting's mean +- std over
    its runs against env steps. results: dicts with "setting" and "curve" (rows with env_steps and the metrics)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.5), squeeze=False)
    for ax, (key, label, ylim, reference) in zip(axes[0], panels):
        for setting in settings_of(results):
            runs = [r for r in results if r["setting"] == setting]
            n = min(len(r["curve"]) for r in runs)
            x = [p["env_steps"] for p in runs[0]["curve"][:n]]
            stats = [mean_std([r["curve"][i][key] for r in runs]) for i in range(n)]
            m, s = np.array([a for a, _ in stats]), np.array([b for _, b in stats])
            line, = ax.plot(x, m, label=f"{setting} ({len(runs)} run{'s' * (len(runs) > 1)})")
            ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2)
            if reference:
                ref = [mean_std([r["curve"][i][reference] for r in runs])[0] for i in range(n)]
                ax.plot(x, ref, "--", color=line.get_color(), alpha=0.7,
                        label=f"{setting}: {reference.replace('_', ' ')}")
        ax.set_xlabel("env steps"), ax.set_ylabel(label), ax.legend(fontsize=7)
        if ylim:
            ax.set_ylim(*ylim)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def machine():
    """The CPU by name and model number (cloud Xeons often share one name), cores, torch."""
    import platform
    info = dict(line.split(":", 1) for line in open("/proc/cpuinfo") if ":" in line) if os.path.exists(
        "/proc/cpuinfo") else {}
    info = {k.strip(): v.strip() for k, v in info.items()}
    cpu = f"{info['model name']} model {info['model']}" if "model name" in info else platform.machine()
    return f"{os.cpu_count()} CPU cores, {cpu}, torch {torch.__version__}"
