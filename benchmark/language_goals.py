"""Benchmark of research question 4 (paper Section 6.2.2, Figure 4): language goal -> reward -> policy.

On one shared, frozen world model, trains a fresh policy for each of the paper's four goals with each of the
three reward methods (translation, naive, extrinsic), 500 updates each, with the command a user would run:
    python somniloquy.py --world-model WM --goal GOAL --reward METHOD
and collects real success, the first update with 10/10 real successes, plan-translation BLEU-4 (the
plan evaluator stops where the mission ends at the goal, or where the model predicts so), wall time.
Then times one batched greedy decode of the 64 x 31 prefixes of imagined plans.

Writes benchmark/results/language_goals.{json,md,png}. Run from the repository root after
benchmark/world_model.py (whose run trained the shared world model), about 40 minutes on 2 CPU cores:
    python benchmark/language_goals.py [--world-model runs/benchmark-babyai/world_model.pt]
Sequences of goals, beyond the paper (minigrid's BeforeInstr judges their real success), go to their own files,
benchmark/results/language_goals-sequences.*:
    python benchmark/language_goals.py --sequences [--world-model ...]
"""

import argparse
import functools
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import narrators  # noqa: E402
import online_runs  # noqa: E402
import somniloquy as S  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
GOALS = ["go to the red key", "go to the blue ball", "go to the green ball", "go to the purple box"]
METHODS = ["translation", "naive", "extrinsic"]
SEQUENCES = ["go to the red key then go to the blue ball", "go to the green ball then go to the purple box",
             "go to the purple box then go to the red key",
             "go to the red key then go to the blue ball then go to the green ball"]  # of the paper's four objects


def run_policy(wm_path, goal, method):
    cmd = [sys.executable, "somniloquy.py", "--world-model", wm_path, "--goal", goal, "--reward", method]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    out_dir = os.path.join(os.path.dirname(wm_path), f"policy-{goal.replace(' ', '_')}-{method}")
    report = json.load(open(os.path.join(out_dir, "report.json")))
    rows = [json.loads(line) for line in open(os.path.join(out_dir, "policy_metrics.jsonl"))]
    return {"goal": goal, "method": method, "wall_s": round(wall, 1), "real_success": report["real_success"],
            "first_full_success_update": report["first_full_success_update"],
            "plan_bleu4": round(report["plan_bleu4"], 3),
            "plan_bleu4_executed": round(executed_steps_bleu(wm_path, goal, out_dir), 3), "plans": report["plans"],
            "modelled": [r["modelled_success"] for r in rows],
            "real": [(r["update"], r["real_success"]) for r in rows if "real_success" in r]}


@torch.no_grad()
def executed_steps_bleu(wm_path, goal, out_dir):
    """Research-only, the stricter plan score: the run's own plan evaluation (``S.evaluate_plans``, same seed,
    same plans) scores each plan's translation up to the model's predicted end against the narration of its
    execution; here the translation of only the steps executed before the mission ended is scored instead,
    which also counts a goal reached one step earlier than the model expected as a miss."""
    spec = S.ENVS["babyai"]
    wm, _, cfg = S.load_world_model(wm_path, S.parse_config([]), spec, adopt=True)
    wm.eval().requires_grad_(False)
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    actor.load_state_dict(torch.load(os.path.join(out_dir, "policy.pt"), weights_only=False)["actor"])
    goal_obj = narrators.parse_babyai_goal(goal)
    goal_ids = S.goal_word_ids(wm.vocab, goal_obj, cfg.device)
    imagined = []

    def plan_lengths(wm, feats):  # the evaluator's own end of a plan, keeping each plan's latents
        imagined.append(feats)
        return S.plan_lengths_from_goal(wm, feats, goal_ids)

    plans, _ = S.evaluate_plans(spec.make(cfg), wm, actor, spec.narrate, cfg.horizon, plan_lengths, seed=(cfg.seed, 2),
                                real_end=functools.partial(S.goal_reached, goal_obj=goal_obj))
    scores = []
    for plan, feats in zip(plans, imagined):
        n = plan["steps"] + 1  # the latent states of the steps executed
        sentence = S.translate(wm, feats[:, :n], torch.tensor([n]))[0]
        scores.append(S.sentence_bleu4(sentence, plan["narration"]))
    return float(np.mean(scores))


def decode_time(wm_path, repeats=5):
    """One batched greedy decode of all 64 x 31 prefixes, for a fresh (random) policy's plans: the longest
    sentences a policy run meets."""
    env = envs.make_env("babyai")
    wm, _, cfg = S.load_world_model(wm_path, S.parse_config([]), S.ENVS["babyai"], adopt=True)
    wm.eval().requires_grad_(False)
    torch.manual_seed(0)
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    h, z = S.start_state(wm, env.reset()[0], cfg.imag_batch)
    feats, _ = wm.rssm.imagine(h, z, cfg.horizon, actor.sample)
    lengths = torch.arange(2, cfg.horizon + 2).expand(cfg.imag_batch, cfg.horizon)
    ids = wm.translator.greedy(feats, lengths)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        wm.translator.greedy(feats, lengths)
        times.append(time.perf_counter() - t)
    return {"prefixes": int(lengths.numel()), "decode_s_median": round(float(np.median(times)), 3),
            "tokens_decoded": int(ids.shape[-1])}


def plot(results, goals, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(goals), figsize=(4 * len(goals), 3.2), sharey=True)
    for ax, goal in zip(axes, goals):
        for r in (r for r in results if r["goal"] == goal):
            line, = ax.plot(np.arange(1, len(r["modelled"]) + 1), r["modelled"], label=f"{r['method']} (model)")
            ax.plot(*zip(*[(u, s / 10) for u, s in r["real"]]), "o", ms=3, color=line.get_color(), alpha=0.6)
        ax.set_title(goal.replace(" then ", ",\nthen "), fontsize=9), ax.set_xlabel("policy update")
        ax.set_ylim(-0.05, 1.05)
    axes[0].set_ylabel("success (line: modelled, dots: real)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world-model", default=os.path.join("runs", "benchmark-babyai", "world_model.pt"))
    parser.add_argument("--sequences", action="store_true", help="the goal sequences of SEQUENCES, not the paper's "
                        "four single goals")
    args = parser.parse_args()
    goals, name = (SEQUENCES, "language_goals-sequences") if args.sequences else (GOALS, "language_goals")
    if not os.path.isfile(args.world_model):
        parser.error(f"{args.world_model} not found: run benchmark/world_model.py first")
    os.makedirs(OUT, exist_ok=True)
    machine = online_runs.machine()
    results = []
    for goal in goals:
        for method in METHODS:
            results.append(run_policy(args.world_model, goal, method))
            r = results[-1]
            print(f"{goal} / {method}: real {r['real_success']}/10, first 10/10 at {r['first_full_success_update']}, "
                  f"plan BLEU-4 {r['plan_bleu4']}, {r['wall_s']} s", flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    speed = decode_time(args.world_model)
    first = next(r for r in results if r["method"] == "translation")
    summary = {"machine": machine, "world_model": args.world_model, "peak_memory_mb_per_run": round(peak_mb),
               "decode": speed, "policy_updates_per_s_translation": round(500 / first["wall_s"], 2),
               "results": results}
    json.dump(summary, open(os.path.join(OUT, f"{name}.json"), "w"), indent=2)
    plot(results, goals, os.path.join(OUT, f"{name}.png"))
    lines = [f"# Research question 4 on BabyAI GoToLocal, layout 100 ({machine})", "",
             "Real success after 500 policy updates (10 real episodes, step limit 31), the first update with "
             "10/10, plan-translation BLEU-4 of the trained policy (translation of the plan up to the model's "
             "predicted end vs narration of its execution; and the stricter score of the translation of only "
             "the steps executed before the mission ended), and the wall time of the command "
             "(500 policy updates + evaluations, world model reused).", "",
             "A sequence's real success is minigrid's own verifier (BeforeInstr of its GoToInstr clauses).", "",
             "| goal | reward | real success | first 10/10 at update | plan BLEU-4 | BLEU-4, executed steps only "
             "| wall time |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        lines.append(f"| {r['goal']} | {r['method']} | {r['real_success']}/10 | {r['first_full_success_update']} "
                     f"| {r['plan_bleu4']:.2f} | {r['plan_bleu4_executed']:.2f} | {r['wall_s']:.0f} s |")
    lines += ["", f"- one batched greedy decode of {speed['prefixes']} prefixes (64 plans x 31, a fresh policy's "
              f"plans, {speed['tokens_decoded']} decoding steps): {speed['decode_s_median']} s",
              f"- peak memory of a policy run: {round(peak_mb)} MB", "", f"![curves]({name}.png)"]
    open(os.path.join(OUT, f"{name}.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
