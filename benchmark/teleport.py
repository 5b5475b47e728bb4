"""Benchmark of research questions 2 and 3 (paper Section 6.3.2, Figure 3): the stochastic teleporter.

Trains Somniloquy online with the command a user would run, for both settings of research question 3
(translation gradients into the world model, the default, and detached) and several seeds:
    python somniloquy.py --env teleport --seed S [--detach-translator] --run-dir runs/benchmark-teleport/...
and collects, from each run's metrics.jsonl, the TVD between the teleporter outcomes read from the translations of
sampled plans and the true probabilities (aggregated as the paper's authors do: per-episode landing frequencies
averaged over the episodes), with the TVD a perfect model would leave with as many plans (the floor), the share of
sentences that cannot be read and the evaluation return, against env steps. One evaluation of a model is noisy (its
start states and its sampled plans): --evals N then evaluates each run's final model N more times, each with other
evaluation seeds, by somniloquy's own evaluate_tvd, and the table gives the mean of those N TVDs and floors beside
the final evaluation's.

Writes benchmark/results/teleport.{json,md,png}. Run from the repository root:
    python benchmark/teleport.py [--seeds 0 1] [--jobs 2] [--evals 10] [--reuse] [-- extra flags for somniloquy.py]
A trial of other settings names itself: --tag NAME puts its runs in runs/benchmark-teleport-NAME/ and its results
in benchmark/results/teleport-NAME.*, e.g. the optional mixture prior of four components:
    python benchmark/teleport.py --tag mix4 --seeds 0 1 -- --prior-components 4
--jobs 2 runs two trainings at once, one CPU thread each (their wall times then are not the default run's;
time the default run alone).
--combine TAG [TAG ...] trains nothing: it puts the results of finished benchmarks (teleport-TAG.json, e.g. runs made
at different times or kept on other machines) into one table and plot, teleport-NAME.* with NAME from --tag.
"""

import argparse
import json
import os
import sys
import time

import torch

from online_runs import (SETTINGS, combined, machine, mean_std, parse_args, plot_settings, run_settings,
                         settings_of)

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import somniloquy as S  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def mean_of(values):
    """The mean of the values that are not None (a TVD is None where no plan used a teleporter); None if none is."""
    values = [v for v in values if v is not None]
    return mean_std(values)[0] if values else None


def reevaluate(run_dir, somniloquy_args, n):
    """``n`` more evaluations of a run's final model, evaluation i with the seeds (seed, 100 + i, env steps) where
    training's last one had (seed, 1, env steps): the model and actor loaded as somniloquy.py's online_report loads
    them, each evaluation somniloquy's evaluate_tvd."""
    spec = S.ENVS["teleport"]
    cfg = S.parse_config(somniloquy_args)
    wm, ckpt, cfg = S.load_world_model(os.path.join(run_dir, "somniloquy.pt"), cfg, spec, adopt=True,
                                       keys=S.ONLINE_KEYS)
    wm.eval().requires_grad_(False)
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden).to(cfg.device)
    actor.load_state_dict(ckpt["actor"])
    env, steps, start = spec.make(cfg), ckpt["history"][-1]["env_steps"], time.perf_counter()
    seeds = [(cfg.seed, 100 + i, steps) for i in range(n)]
    rows = [S.evaluate_tvd(env, wm, actor, cfg, seed=seed) for seed in seeds]
    every = {k: [r[k] for r in rows] for k in ("tvd", "floor", "unreadable", "return")}
    return {"n": n, "seeds": seeds, **every, **{f"{k}_mean": mean_of(every[k]) for k in every},
            "eval_s": round(time.perf_counter() - start, 1)}


def summarise(setting, seed, run, reevaluated, reused):
    evals = run["evals"]
    return {"setting": setting, "seed": seed, "wall_s": run["wall_s"],
            "peak_mb": None if reused else run["peak_mb"],  # a reused run's process only redid its report
            "training_s": round(run["timing"]["explore_s"] + run["timing"]["train_s"]),
            "final": {k: evals[-1][k] for k in ("tvd", "floor", "per_teleporter", "return", "success", "unreadable")},
            "reevaluated": reevaluated, "plan_bleu4": run["report"]["plan_bleu4"],
            "curve": [{k: r[k] for k in ("env_steps", "tvd", "floor", "return")} for r in evals]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--tag", default="", help="a trial's name: its own run and result files")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--evals", type=int, default=10, help="more evaluations of each run's final model, each with "
                        "other evaluation seeds; the table gives their mean TVD beside the final one (0: none)")
    parser.add_argument("--reuse", action="store_true", help="reuse finished runs of the same settings (somniloquy.py "
                        "then only redoes their report); peak memory is then not measured")
    parser.add_argument("--combine", nargs="+", metavar="TAG", help="train nothing: one table and plot of the "
                        "results in benchmark/results/teleport-TAG.json for each TAG")
    args = parse_args(parser, OUT)
    args.name = "teleport" + (f"-{args.tag}" if args.tag else "")
    if args.evals < 0:
        parser.error("--evals must be 0 or more")
    if args.combine:
        return combine(args, combined(parser, args, OUT, "teleport"))
    runs = [(setting, seed, os.path.join("runs", f"benchmark-{args.name}", f"{setting.replace(' ', '-')}-seed{seed}"),
             ["--env", "teleport", "--seed", str(seed), *([] if args.reuse else ["--retrain"]), *args.extra])
            for seed in args.seeds for setting in args.settings]
    S.parse_config([*runs[0][3], *SETTINGS[runs[0][0]]])  # flags somniloquy.py refuses: refused now, not after a run
    if args.jobs > 1:
        torch.set_num_threads(1)  # the re-evaluations run here while other trainings go on, one thread each
    where = {(setting, seed): (run_dir, run_args) for setting, seed, run_dir, run_args in runs}

    def summary(setting, seed, run):
        run_dir, run_args = where[(setting, seed)]
        reevaluated = reevaluate(run_dir, [*run_args, *SETTINGS[setting]], args.evals) if args.evals else None
        return summarise(setting, seed, run, reevaluated, args.reuse)

    run_settings(runs, args.jobs, summary, lambda results: write(results, args, *this_invocation(args, results)),
                 lambda r: f"{r['setting']} seed {r['seed']}: final TVD {r['final']['tvd']}, mean of "
                           f"{args.evals} more evaluations {(r['reevaluated'] or {}).get('tvd_mean')}, "
                           f"return {r['final']['return']:.2f}, trained in {r['training_s']} s")
    print(open(os.path.join(OUT, f"{args.name}.md")).read())


def combine(args, sources):
    """One report of several finished benchmarks: their results side by side, each source's machine and flags named."""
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
    """A benchmark's provenance s in a few words (older result files did not record threads)."""
    threads = f", {s['threads_per_run'] or 'all'} CPU thread(s) each" if "threads_per_run" in s else ""
    return f"{s['jobs']} at a time{threads}, flags `{' '.join(s['extra_flags']) or 'defaults'}`"


def this_invocation(args, results):
    """What write() says of runs this invocation made: machine and flags, a line for the table, their peak memory."""
    peaks = [r["peak_mb"] for r in results if r.get("peak_mb") is not None]
    threads = "1" if args.jobs > 1 else os.environ.get("OMP_NUM_THREADS")  # None: torch's default, every core
    provenance = {"machine": machine(), "jobs": args.jobs, "threads_per_run": threads, "extra_flags": args.extra,
                  "reused": args.reuse, "evals": args.evals}
    return provenance, f"Runs: {how_run(provenance)}.", max(peaks) if peaks else None


def write(results, args, provenance, runs_line, peak_mb):
    """teleport-NAME.{json,png,md}: each run's final evaluation and the mean of its re-evaluations, mean +- std per
    setting, curves; provenance (machine, flags), runs_line and peak_mb (the largest run's; None: not measured) say
    where the results come from."""
    summary = {**provenance, "peak_memory_mb_per_run": peak_mb, "results": results}
    json.dump(summary, open(os.path.join(OUT, f"{args.name}.json"), "w"), indent=2)
    plot_settings(results, [("tvd", "TVD (episodes averaged)", (0, 1), "floor"),
                            ("return", "evaluation return", (-0.05, 1.05), None)],
                  os.path.join(OUT, f"{args.name}.png"))
    n = sorted({r["reevaluated"]["n"] for r in results if r.get("reevaluated")})
    n = "/".join(map(str, n)) or "0"
    fmt = lambda v, digits=3: "-" if v is None else f"{v:.{digits}f}"  # noqa: E731
    pm = lambda values, digits=3, unit="": "-" if mean_of(values) is None else (  # noqa: E731
        f"{mean_of(values):.{digits}f} ± {mean_std(values)[1]:.{digits}f}{unit}")
    lines = [f"# Research questions 2 and 3 on the stochastic teleporter ({summary['machine']})", "",
             f"Final evaluation of each run (15 episodes; 30 sampled plans of 15 steps from each start state), and the "
             f"mean ± std of {n} more evaluations of its final model, each with other evaluation seeds; the floor is "
             f"the TVD a perfect model leaves with as many plans. {runs_line}", "",
             f"| setting | seed | final TVD (floor) | {n} more evaluations: TVD (floor) | unreadable | eval return | "
             "plan BLEU-4 | training time | wall time | peak memory |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        f, again = r["final"], r.get("reevaluated") or {}
        lines.append(f"| {r['setting']} | {r['seed']} | {fmt(f['tvd'])} ({fmt(f['floor'])}) | "
                     f"{pm(again.get('tvd', []))} ({fmt(again.get('floor_mean'))}) | {fmt(f['unreadable'])} | "
                     f"{f['return']:.2f} | {r['plan_bleu4']:.2f} | {r.get('training_s', '-')} s | "
                     f"{r['wall_s']:.0f} s | "
                     f"{'-' if r.get('peak_mb') is None else str(r['peak_mb']) + ' MB'} |")
    for setting in settings_of(results):
        runs = [r for r in results if r["setting"] == setting]
        finals, agains = [r["final"] for r in runs], [r.get("reevaluated") or {} for r in runs]
        floor, floor_again = mean_of([f["floor"] for f in finals]), mean_of([a.get("floor_mean") for a in agains])
        lines.append(f"| **{setting}, mean ± std** | {len(runs)} seed{'s' * (len(runs) > 1)} | "
                     f"{pm([f['tvd'] for f in finals])} "
                     f"({fmt(floor)}) | {pm([a.get('tvd_mean') for a in agains])} ({fmt(floor_again)}) | "
                     f"{fmt(mean_of([f['unreadable'] for f in finals]))} | {pm([f['return'] for f in finals], 2)} "
                     f"| | {pm([r.get('training_s') for r in runs], 0, ' s')} | "
                     f"{pm([r['wall_s'] for r in runs], 0, ' s')} | "
                     f"{pm([r.get('peak_mb') for r in runs], 0, ' MB')} |")
    memory = "not measured (reused runs)" if peak_mb is None else f"{peak_mb} MB"
    lines += ["", "- training time: prefill, updates and evaluations, from each run's checkpoint; wall time: the whole "
              "somniloquy.py process (its final report too); peak memory: that process's",
              f"- the largest peak memory of a run: {memory}", "", f"![curves]({args.name}.png)"]
    open(os.path.join(OUT, f"{args.name}.md"), "w").write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
