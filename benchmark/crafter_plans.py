"""Benchmark of research questions 1 and 3 on Crafter (paper Section 6.3.1, Figure 2, Crafter half).

Trains Somniloquy online with the command a user would run, for both settings of research question 3
(translation gradients into the world model, the default, and detached) in several worlds:
    python somniloquy.py --env crafter --world-seed W [--detach-translator]
(in the run directories that command uses by default, so a finished default run is reused, not retrained, and
a killed one goes on from its checkpoint). From each run's metrics.jsonl: the plan-translation BLEU-4 of plans vs
their execution, the best constant sentence's BLEU-4 on the same narrations and the share of plans it narrates,
exact match, evaluation return and achievements, against env steps. From each final model (crafter_ceiling.py's
analyse, the final evaluation redone): the ceiling of its plans, the BLEU-4 of their posterior windows, a random
policy's return in the same world, and where the plans' shortfall lies. The skill is (plan - C) / (1 - C) for the
best constant C: how much of what a constant leaves the plans say.

Writes benchmark/results/crafter.{json,md,png}. Run from the repository root:
    python benchmark/crafter_plans.py [--worlds 0 1 2] [--jobs 2] [-- extra flags for somniloquy.py]
--jobs 2 runs two trainings at once, one CPU thread each (their wall times then are not the default run's).
A trial of other settings names itself: --tag NAME puts its runs in runs/benchmark-crafter-NAME/ and its results
in benchmark/results/crafter-NAME.*, e.g. python benchmark/crafter_plans.py --tag cnn16 --worlds 0 -- --cnn-depth 16
(a finished run there is reused, not retrained).
--combine TAG [TAG ...] trains nothing: it puts the results of finished benchmarks (crafter-TAG.json, e.g. one world and
setting per session) into one table and plot, crafter-NAME.* with NAME from --tag; each row names its machine.
"""

import argparse
import json
import os

from crafter_ceiling import analyse
from online_runs import (SETTINGS, combined, machine, mean_std, parse_args, plot_settings, run_settings,
                         settings_of)

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
CURVE = ("plan_bleu4", "constant_bleu4", "constant_share", "exact_match", "return", "achievements")
COLUMNS = (("plan BLEU-4", "plan_bleu4", "{:.3f}"), ("skill", "skill", "{:.2f}"),
           ("best constant", "constant_bleu4", "{:.3f}"), ("its share", "constant_share", "{:.0%}"),
           ("ceiling", "ceiling_bleu4", "{:.2f}"), ("posterior windows", "posterior_bleu4", "{:.3f}"),
           ("eval return", "return", "{:.2f}"), ("random return", "random_return", "{:.2f}"),
           ("achievements", "achievements", "{:.1f}"), ("random achievements", "random_achievements", "{:.1f}"))


def skill(plan, constant):
    return (plan - constant) / (1 - constant)


def summarise(setting, world, run, run_dir):
    evals, final = run["evals"], analyse(run_dir, samples=8)
    last = evals[-1]
    return {"setting": setting, "world": world, "machine": machine(), "wall_s": run["wall_s"],
            "train_s": run["timing"]["train_s"],
            "peak_mb": run["peak_mb"],
            "final": {**{k: last[k] for k in (*CURVE, "unlocked", "constant", "plans_scored")},
                      "skill": skill(last["plan_bleu4"], last["constant_bleu4"]),
                      **{k: final[k] for k in ("ceiling_bleu4", "posterior_bleu4", "random_return",
                                               "random_achievements", "agree", "shortfall")},
                      "analysed_plan_bleu4": final["plan_bleu4"]},
            "curve": [{k: r[k] for k in ("env_steps", *CURVE)} for r in evals]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tag", default="", help="a trial's name: its own run and result files")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--combine", nargs="+", metavar="TAG", help="train nothing: one table and plot of the "
                        "results in benchmark/results/crafter-TAG.json for each TAG")
    args = parse_args(parser, OUT)
    args.name = "crafter" + (f"-{args.tag}" if args.tag else "")
    if args.combine:
        sources = combined(parser, args, OUT, "crafter")
        results = [{"machine": s["machine"], **r} for s in sources.values() for r in s["results"]]
        described = "; ".join(f"`{name}` ({s['jobs']} at a time, flags `{' '.join(s['extra_flags']) or 'defaults'}`)"
                              for name, s in sources.items())
        write(results, args, {"combined_from": {name: {k: v for k, v in s.items() if k != "results"}
                                                for name, s in sources.items()}}, f"Runs combined from {described}.")
        print(open(os.path.join(OUT, f"{args.name}.md")).read())
        return
    run_dir = lambda setting, world: (  # noqa: E731
        os.path.join("runs", f"benchmark-{args.name}", f"{setting.replace(' ', '-')}-world{world}") if args.tag
        else os.path.join("runs", f"crafter{'-detached' * (setting == 'detached')}-world{world}-seed0"))
    runs = [(setting, world, run_dir(setting, world), ["--env", "crafter", "--world-seed", str(world), *args.extra])
            for world in args.worlds for setting in args.settings]
    dirs = {(setting, world): d for setting, world, d, _ in runs}
    run_settings(runs, args.jobs, lambda setting, world, run: summarise(setting, world, run, dirs[setting, world]),
                 lambda results: write(results, args, {"jobs": args.jobs, "extra_flags": args.extra},
                                       f"Runs: {args.jobs} at a time; flags: `{' '.join(args.extra) or 'defaults'}`."),
                 lambda r: f"{r['setting']} world {r['world']}: plan BLEU-4 {r['final']['plan_bleu4']:.2f} (best "
                           f"constant {r['final']['constant_bleu4']:.2f}, skill {r['final']['skill']:.2f}), return "
                           f"{r['final']['return']:.2f} (random {r['final']['random_return']:.2f})")
    print(open(os.path.join(OUT, f"{args.name}.md")).read())


def write(results, args, provenance, runs_line):
    """crafter-NAME.{json,png,md}: a table per world, mean +- std per setting, the shortfall, curves; provenance and
    runs_line say where the results come from, and each row names the machine it ran on."""
    machines = sorted({r["machine"] for r in results})
    where = machines[0] if len(machines) == 1 else "several machines, named in each row"
    json.dump({"machine": where, **provenance, "results": results}, open(os.path.join(OUT, f"{args.name}.json"), "w"),
              indent=2)
    plot_settings(results, [("plan_bleu4", "plan-translation BLEU-4", (0, 1), "constant_bleu4"),
                            ("return", "evaluation return", None, None)], os.path.join(OUT, f"{args.name}.png"))
    lines = [f"# Research questions 1 and 3 on Crafter ({where})", "",
             "Final evaluation of each run: 15 episodes of 16-state plans (the paper's), each imagined with the greedy "
             "actor and the prior's mode, translated, then executed open-loop and scored by BLEU-4 against the "
             "narration of its execution. Best constant: the one sentence that scores best on the same narrations, "
             "and the share of plans it narrates exactly; skill: (plan - constant) / (1 - constant); ceiling: each "
             "plan re-executed 8 times with crafter's generator reseeded, the BLEU medoid of those scored against the "
             "real narration (an estimate of the best any translator could do, not a bound); posterior windows: the "
             "translations of what the model saw of each executed plan. Random: a uniform-random policy, 15 episodes "
             f"in the same world. {runs_line}"]
    for world in sorted({r["world"] for r in results}):
        lines += ["", f"World {world}:", "", "| setting | " + " | ".join(c for c, _, _ in COLUMNS)
                  + " | unlocked | training time | peak memory | machine |", "|---" * (len(COLUMNS) + 5) + "|"]
        for r in [r for r in results if r["world"] == world]:
            f = r["final"]
            lines.append(f"| {r['setting']} | " + " | ".join(fmt.format(f[k]) for _, k, fmt in COLUMNS)
                         + f" | {', '.join(f['unlocked']) or '-'} | {r['train_s'] / 60:.0f} min | {r['peak_mb']} MB | "
                         f"{r['machine']} |")
    lines += ["", "Mean ± std over worlds:", "", "| setting | worlds | " + " | ".join(c for c, _, _ in COLUMNS) + " |",
              "|---" * (len(COLUMNS) + 2) + "|"]
    for setting in settings_of(results):
        runs = [r["final"] for r in results if r["setting"] == setting]
        cells = [mean_std([f[k] for f in runs]) for _, k, _ in COLUMNS]
        lines.append(f"| {setting} | {len(runs)} | " + " | ".join(
            f"{fmt.format(m)} ± {fmt.format(sd)}" for (_, _, fmt), (m, sd) in zip(COLUMNS, cells)) + " |")
    first = results[0]
    gap = first["final"]["shortfall"]
    lines += ["", f"Where the plans' shortfall from 1 lies ({first['setting']}, world {first['world']}, its final "
              f"evaluation): reading the posterior {gap['reading']:.2f} (1 - posterior windows: the translator and the "
              f"latents, the outcome seen), imagination {gap['imagination']:.2f} (posterior windows - plans), of which "
              f"chance, what no prediction could know, is about {gap['chance']:.2f} (1 - ceiling).", "",
              f"![curves]({args.name}.png)"]
    open(os.path.join(OUT, f"{args.name}.md"), "w").write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
