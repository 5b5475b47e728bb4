"""Benchmark of research questions 1 and 3 on Crafter (paper Section 6.3.1, Figure 2, Crafter half).

Trains Somniloquy online with the command a user would run, for both settings of research question 3
(translation gradients into the world model, the default, and detached) in several worlds:
    python somniloquy.py --env crafter --world-seed W [--detach-translator]
(in the run directories that command uses by default, so a finished default run is reused, not retrained, and
a killed one goes on from its checkpoint), and collects from each run's metrics.jsonl: the plan-translation
BLEU-4 of plans vs their execution, one constant sentence's BLEU-4 on the same narrations, exact match, the
BLEU-4 of posterior windows of the evaluation episodes, evaluation return and achievements, and a random
policy's return and achievements in the same world, against env steps.

Writes benchmark/results/crafter.{json,md,png}. Run from the repository root:
    python benchmark/crafter_plans.py [--worlds 0 1] [--jobs 2] [-- extra flags for somniloquy.py]
--jobs 2 runs two trainings at once, one CPU thread each (their wall times then are not the default run's).
A trial of other settings names itself: --tag NAME puts its runs in runs/benchmark-crafter-NAME/ and its results
in benchmark/results/crafter-NAME.*, e.g. python benchmark/crafter_plans.py --tag cnn16 --worlds 0 -- --cnn-depth 16
(a finished run there is reused, not retrained).
"""

import argparse
import json
import os
import resource

from online_runs import SETTINGS, machine, mean_std, parse_args, plot_settings, run_settings

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
FINAL = ("plan_bleu4", "constant_bleu4", "exact_match", "posterior_bleu4", "return", "achievements",
         "random_return", "random_achievements")


def summarise(setting, world, run):
    evals = run["evals"]
    return {"setting": setting, "world": world, "wall_s": run["wall_s"], "train_s": run["timing"]["train_s"],
            "final": {k: evals[-1][k] for k in (*FINAL, "unlocked", "constant", "plans_scored")},
            "curve": [{k: r[k] for k in ("env_steps", *FINAL)} for r in evals]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--tag", default="", help="a trial's name: its own run and result files")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    args = parse_args(parser, OUT)
    args.name = "crafter" + (f"-{args.tag}" if args.tag else "")
    run_dir = lambda setting, world: (  # noqa: E731
        os.path.join("runs", f"benchmark-{args.name}", f"{setting.replace(' ', '-')}-world{world}") if args.tag
        else os.path.join("runs", f"crafter{'-detached' * (setting == 'detached')}-world{world}-seed0"))
    runs = [(setting, world, run_dir(setting, world), ["--env", "crafter", "--world-seed", str(world), *args.extra])
            for world in args.worlds for setting in args.settings]
    run_settings(runs, args.jobs, summarise, lambda results: write(results, args),
                 lambda r: f"{r['setting']} world {r['world']}: plan BLEU-4 {r['final']['plan_bleu4']:.2f} (constant "
                           f"{r['final']['constant_bleu4']:.2f}), return {r['final']['return']:.2f} (random "
                           f"{r['final']['random_return']:.2f})")
    print(open(os.path.join(OUT, f"{args.name}.md")).read())


def write(results, args):
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    json.dump({"machine": machine(), "jobs": args.jobs, "extra_flags": args.extra,
               "peak_memory_mb_per_run": round(peak_mb), "results": results},
              open(os.path.join(OUT, f"{args.name}.json"), "w"), indent=2)
    plot_settings(results, [("plan_bleu4", "plan-translation BLEU-4", (0, 1), "constant_bleu4"),
                            ("return", "evaluation return", None, "random_return")],
                  os.path.join(OUT, f"{args.name}.png"))
    lines = [f"# Research questions 1 and 3 on Crafter ({machine()})", "",
             "Final evaluation of each run: 15 episodes of 16-state plans (the paper's), each translated before "
             "it is executed open-loop, BLEU-4 against the narration of its execution; the constant sentence is "
             "the most frequent narration, scored on the same narrations; posterior: consecutive 16-step windows "
             f"of the evaluation episodes. Runs: {args.jobs} at a time; flags: `{' '.join(args.extra) or 'defaults'}`.",
             "", "| setting | world | plan BLEU-4 | constant sentence | exact match | posterior BLEU-4 | eval return "
             "(random) | achievements per episode (random) | unlocked | training time |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        f = r["final"]
        lines.append(f"| {r['setting']} | {r['world']} | {f['plan_bleu4']:.3f} | {f['constant_bleu4']:.3f} | "
                     f"{100 * f['exact_match']:.0f}% | {f['posterior_bleu4']:.3f} | {f['return']:.2f} "
                     f"({f['random_return']:.2f}) | {f['achievements']:.1f} ({f['random_achievements']:.1f}) | "
                     f"{', '.join(f['unlocked']) or '-'} | {r['train_s'] / 60:.0f} min |")
    for setting in SETTINGS:
        runs = [r["final"] for r in results if r["setting"] == setting]
        if runs:
            cells = [mean_std([f[k] for f in runs]) for k in FINAL]
            (b, bs), (c, cs), (e, es), (p, ps), (ret, rs), (a, as_), (rr, _), (ra, _) = cells
            lines.append(f"| **{setting}, mean ± std** | {len(runs)} worlds | {b:.3f} ± {bs:.3f} | "
                         f"{c:.3f} ± {cs:.3f} | {100 * e:.0f}% | {p:.3f} ± {ps:.3f} | {ret:.2f} ± {rs:.2f} "
                         f"({rr:.2f}) | {a:.1f} ± {as_:.1f} ({ra:.1f}) | | |")
    lines += ["", f"- peak memory of a run this benchmark started: {round(peak_mb)} MB (a finished run is reused: "
              "then only its report is redone)", "", f"![curves]({args.name}.png)"]
    open(os.path.join(OUT, f"{args.name}.md"), "w").write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
