"""Benchmark of research questions 2 and 3 (paper Section 6.3.2, Figure 3): the stochastic teleporter.

Trains Somniloquy online with the command a user would run, for both settings of research question 3
(translation gradients into the world model, the default, and detached) and several seeds:
    python somniloquy.py --env teleport --seed S [--detach-translator] --run-dir runs/benchmark-teleport/...
and collects, from each run's metrics.jsonl, the mean TVD between the teleporter outcomes read from the
translations of sampled plans and the true probabilities (the headline: aggregated as the paper's authors do,
per-episode landing frequencies averaged over the episodes; beside it the mean over start states and the pooled
TVD), each with the TVD a perfect model would leave with as many plans, and the evaluation return, against env
steps.

Writes benchmark/results/teleport.{json,md,png}. Run from the repository root:
    python benchmark/teleport.py [--seeds 0 1] [--jobs 2] [--reuse] [-- extra flags for somniloquy.py]
A trial of other settings names itself: --tag NAME puts its runs in runs/benchmark-teleport-NAME/ and its results
in benchmark/results/teleport-NAME.*, e.g. python benchmark/teleport.py --tag fbdyn0 --seeds 0 -- --free-bits-dyn 0
--jobs 2 runs two trainings at once, one CPU thread each (their wall times then are not the default run's;
time the default run alone).
--combine TAG [TAG ...] trains nothing: it puts the results of finished benchmarks (teleport-TAG.json, e.g. runs made
at different times or kept on other machines) into one table and plot, teleport-NAME.* with NAME from --tag.
"""

import argparse
import json
import os
import resource

from online_runs import SETTINGS, machine, mean_std, parse_args, plot_settings, run_settings

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def summarise(setting, seed, run):
    evals = run["evals"]
    return {"setting": setting, "seed": seed, "wall_s": run["wall_s"],
            "training_s": round(run["timing"]["explore_s"] + run["timing"]["train_s"]),
            "final": {**{k: evals[-1][k] for k in ("tvd", "floor", "per_teleporter", "mean_tvd", "floor_tvd",
                                                    "pooled_tvd", "pooled_floor_tvd", "return", "success",
                                                    "unreadable", "pooled_per_teleporter")},
                      "authors_reading": evals[-1].get("authors_reading")},  # None: a run before session 24
            "plan_bleu4": run["report"]["plan_bleu4"],
            "curve": [{k: r[k] for k in ("env_steps", "tvd", "floor", "mean_tvd", "floor_tvd", "pooled_tvd", "return")}
                      for r in evals]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--tag", default="", help="a trial's name: its own run and result files")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--reuse", action="store_true", help="reuse finished runs of the same settings (somniloquy.py "
                        "then only redoes their report); peak memory is then not measured")
    parser.add_argument("--combine", nargs="+", metavar="TAG", help="train nothing: one table and plot of the "
                        "results in benchmark/results/teleport-TAG.json for each TAG")
    args = parse_args(parser, OUT)
    args.name = "teleport" + (f"-{args.tag}" if args.tag else "")
    if args.combine:
        missing = [tag for tag in args.combine if not os.path.exists(os.path.join(OUT, f"teleport-{tag}.json"))]
        if missing:
            parser.error(f"--combine: no benchmark/results/teleport-TAG.json for {', '.join(missing)}")
        if args.extra or args.reuse:
            parser.error("--combine trains nothing: it takes no --reuse and no flags for somniloquy.py")
        if args.tag in args.combine:
            parser.error(f"--combine: --tag {args.tag} would overwrite one of the results it combines")
        return combine(args)
    runs = [(setting, seed, os.path.join("runs", f"benchmark-{args.name}", f"{setting.replace(' ', '-')}-seed{seed}"),
             ["--env", "teleport", "--seed", str(seed), *([] if args.reuse else ["--retrain"]), *args.extra])
            for seed in args.seeds for setting in args.settings]
    run_settings(runs, args.jobs, summarise, lambda results: write(results, args, *this_invocation(args)),
                 lambda r: f"{r['setting']} seed {r['seed']}: final TVD {r['final']['tvd']}, "
                           f"return {r['final']['return']:.2f}, trained in {r['training_s']} s")
    print(open(os.path.join(OUT, f"{args.name}.md")).read())


def combine(args):
    """One report of several finished benchmarks: their results side by side, each source's machine and flags named."""
    sources = {f"teleport-{tag}.json": json.load(open(os.path.join(OUT, f"teleport-{tag}.json")))
               for tag in args.combine}
    results = [r for s in sources.values() for r in s["results"]]
    peaks = [s["peak_memory_mb_per_run"] for s in sources.values() if s["peak_memory_mb_per_run"]]
    described = "; ".join(f"`{name}` ({s['machine']}, {how_run(s)})" for name, s in sources.items())
    machines = {s["machine"] for s in sources.values()}
    write(results, args, {"machine": machines.pop() if len(machines) == 1 else "several machines, named below",
                          "combined_from": {name: {k: v for k, v in s.items() if k != "results"}
                                            for name, s in sources.items()}},
          f"Runs combined from {described}.", max(peaks) if peaks else None)
    print(open(os.path.join(OUT, f"{args.name}.md")).read())


def how_run(s):
    """A benchmark's provenance s in a few words (benchmarks before session 22 did not record threads)."""
    threads = f", {s['threads_per_run'] or 'all'} CPU thread(s) each" if "threads_per_run" in s else ""
    return f"{s['jobs']} at a time{threads}, flags `{' '.join(s['extra_flags']) or 'defaults'}`"


def this_invocation(args):
    """What write() says of runs this invocation made: machine and flags, a line for the table, their peak memory."""
    peak_mb = None if args.reuse else round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)
    threads = "1" if args.jobs > 1 else os.environ.get("OMP_NUM_THREADS")  # None: torch's default, every core
    provenance = {"machine": machine(), "jobs": args.jobs, "threads_per_run": threads, "extra_flags": args.extra,
                  "reused": args.reuse}
    return provenance, f"Runs: {how_run(provenance)}.", peak_mb


def authors_cell(finals):
    """The headline with the sentences read as the paper's authors read them: one run's (its floor), or several runs'
    mean ± std; "-" where a run did not record it (runs before session 24)."""
    if not all((f.get("authors_reading") or {}).get("tvd") is not None for f in finals):
        return "-"
    if len(finals) == 1:
        return f"{finals[0]['authors_reading']['tvd']:.3f} ({finals[0]['authors_reading']['floor']:.3f})"
    mean, std = mean_std([f["authors_reading"]["tvd"] for f in finals])
    return f"{mean:.3f} ± {std:.3f}"


def write(results, args, provenance, runs_line, peak_mb):
    """teleport-NAME.{json,png,md}: each run's final evaluation, mean +- std per setting, curves; provenance (machine,
    flags), runs_line and peak_mb (None: not measured) say where the results come from."""
    summary = {**provenance, "peak_memory_mb_per_run": peak_mb, "results": results}
    json.dump(summary, open(os.path.join(OUT, f"{args.name}.json"), "w"), indent=2)
    plot_settings(results, [("tvd", "TVD (episodes averaged)", (0, 1), "floor"),
                            ("return", "evaluation return", (-0.05, 1.05), None)],
                  os.path.join(OUT, f"{args.name}.png"))
    lines = [f"# Research questions 2 and 3 on the stochastic teleporter ({summary['machine']})", "",
             f"Final evaluation of each run (15 episodes; 30 sampled plans of 15 steps from each start state). "
             f"{runs_line}", "",
             "| setting | seed | TVD (perfect-model floor) | per start state (floor) | pooled (floor) | unreadable | "
             "TVD, sentences read as the paper's authors read them (floor) | eval return | plan BLEU-4 | "
             "training time |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for r in results:
        f = r["final"]
        lines.append(f"| {r['setting']} | {r['seed']} | {fmt(f['tvd'])} ({fmt(f['floor'])}) | {fmt(f['mean_tvd'])} "
                     f"({fmt(f['floor_tvd'])}) | {fmt(f['pooled_tvd'])} ({fmt(f['pooled_floor_tvd'])}) | "
                     f"{f['unreadable']:.3f} | {authors_cell([f])} | "
                     f"{f['return']:.2f} | {r['plan_bleu4']:.2f} | {r['training_s']} s |")
    for setting in SETTINGS:
        runs = [r["final"] for r in results if r["setting"] == setting]
        if runs:
            (t, ts), (ret, rs) = mean_std([f["tvd"] for f in runs]), mean_std([f["return"] for f in runs])
            (m, ms), (p, ps) = mean_std([f["mean_tvd"] for f in runs]), mean_std([f["pooled_tvd"] for f in runs])
            lines.append(f"| **{setting}, mean ± std** | {len(runs)} seeds | {t:.3f} ± {ts:.3f} | "
                         f"{m:.3f} ± {ms:.3f} | {p:.3f} ± {ps:.3f} | | {authors_cell(runs)} | {ret:.2f} ± {rs:.2f} "
                         f"| | |")
    memory = "not measured (reused runs)" if peak_mb is None else f"{peak_mb} MB"
    lines += ["", "- training time: prefill, updates and evaluations, from each run's checkpoint",
              f"- peak memory of a run: {memory}", "", f"![curves]({args.name}.png)"]
    open(os.path.join(OUT, f"{args.name}.md"), "w").write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
