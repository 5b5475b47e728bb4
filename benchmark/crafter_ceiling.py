"""How much of a Crafter plan's narration could any translator foresee? The ceiling of plan BLEU-4 (issue 10).

Crafter draws from one random generator for what the agent cannot control: cows and zombies wander, spawn and
despawn, a sapling is found with probability 0.1 per try, a zombie's hit and a skeleton's arrow land at random.
So the same actions from the same real state can be narrated differently. For each plan start this script
executes the plan's actions K more times from an exact copy of the real state with the generator reseeded, and
reports, beside the real narration of the execution:
- agree: the share of starts where all K + 1 narrations are one sentence;
- a sampled outcome: mean BLEU-4 of one of the K narrations against the real one (a translator that says one
  correct sample of the dynamics would score this);
- best sentence: BLEU-4 against the real narration of the one of the K narrations with the highest mean BLEU-4
  against the other K - 1 (an estimate of the best a deterministic translator could score knowing the true state,
  the hidden hunger, thirst and fatigue counters included, and the actions: a ceiling for any world model);
- the constant sentence (the most frequent real narration) on the same narrations.
Actions: uniform random play, and, with --run DIR, the plans of that run's final evaluation (its greedy actor
replayed exactly: the env is deterministic).

Writes benchmark/results/crafter_ceiling.{json,md}. Run from the repository root:
    python benchmark/crafter_ceiling.py [--worlds 0 1] [--samples 8] [--run runs/crafter-world0-seed0 ...]
"""

import argparse
import copy
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import narrators  # noqa: E402
import somniloquy as S  # noqa: E402
from online_runs import machine  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def branch(env, seed):
    """An exact copy of the env's current state whose random generator is reseeded (creatures share it)."""
    twin = copy.copy(env)
    twin._env = copy.deepcopy(env._env, {id(env._env._textures): env._env._textures})
    twin._env._world.random.seed(seed)
    return twin


def outcomes(env, state, actions, samples, seed):
    """Narrations of ``actions`` executed from the env's current state (narrator state ``state``) ``samples`` times."""
    said = []
    for k in range(samples):
        twin, states = branch(env, seed + k), [state]
        for a in actions:
            _, _, terminated, truncated, info = twin.step(a)
            states.append(info["narrator_state"])
            if terminated or truncated:
                break
        said.append(narrators.narrate_crafter(np.array(states)))
    return said


def scores(starts):
    """starts: [(real narration, [K sampled narrations])] -> the figures of the module docstring."""
    bleu = S.sentence_bleu4
    sampled, best, agree = [], [], []
    for real, said in starts:
        sampled.append(np.mean([bleu(s, real) for s in said]))
        typical = max(said, key=lambda s: np.mean([bleu(s, o) for o in said if o is not s] or [1.0]))
        best.append(bleu(typical, real))
        agree.append(all(s == real for s in said))
    reals = [r for r, _ in starts]
    constant = S.constant_sentence(reals)
    return {"starts": len(starts), "agree": float(np.mean(agree)), "sampled_bleu4": float(np.mean(sampled)),
            "best_sentence_bleu4": float(np.mean(best)),
            "constant_bleu4": float(np.mean([bleu(constant, r) for r in reals])), "constant": constant}


def random_play(world, steps, length, samples, seed):
    """Uniform random actions in consecutive plans of ``length`` states."""
    env, rng, starts = envs.make_env("crafter", world_seed=world), np.random.default_rng(seed), []
    _, info = env.reset()
    for _ in range(steps // (length - 1)):
        actions = rng.integers(0, env.action_space.n, length - 1).tolist()
        said = outcomes(env, info["narrator_state"], actions, samples, seed=1000 + len(starts) * samples)
        states = [info["narrator_state"]]
        for a in actions:
            _, _, terminated, truncated, info = env.step(a)
            states.append(info["narrator_state"])
            if terminated or truncated:
                _, info = env.reset()
                break
        starts.append((narrators.narrate_crafter(np.array(states)), said))
    return starts


@torch.no_grad()
def run_plans(run_dir, samples):
    """The plans of a trained run's final evaluation (evaluate_crafter's), each replayed ``samples`` more times."""
    path = os.path.join(run_dir, "somniloquy.pt")
    world = S.read_checkpoint(path, "cpu")["settings"]["world_seed"]  # a run of any world, not only the default's
    cfg = S.parse_config(["--env", "crafter", "--world-seed", str(world)])
    wm, ckpt, cfg = S.load_world_model(path, cfg, S.ENVS["crafter"], adopt=True, keys=S.ONLINE_KEYS)
    wm.eval().requires_grad_(False)
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    actor.load_state_dict(ckpt["actor"])
    env = envs.make_env("crafter", world_seed=cfg.world_seed)
    plans, records = S.evaluate_plans(env, wm, actor, narrators.narrate_crafter, cfg.horizon,
                                      S.plan_lengths_from_continue, (cfg.seed, 1, cfg.env_steps),
                                      episodes=cfg.eval_episodes)  # the seed of the run's final evaluation
    starts = []
    for episode, record in enumerate(records):
        _, info = env.reset()
        at = 0  # steps taken in this episode
        for p in [p for p in plans if p["episode"] == episode]:
            for a in record["action"][at + 1:p["start"] + 1]:  # record["action"][t] led to state t
                env.step(int(a))
            at = p["start"]
            actions = [int(a) for a in record["action"][at + 1:at + 1 + p["steps"]]]
            starts.append((p["narration"], outcomes(env, record["narrator_state"][at], actions, samples,
                                                    seed=1000 + len(starts) * samples)))
    return cfg.world_seed, plans, starts


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--samples", type=int, default=8, help="reseeded executions per plan start")
    parser.add_argument("--steps", type=int, default=3000, help="random-play env steps per world")
    parser.add_argument("--run", nargs="*", default=[], help="trained Crafter run directories")
    args = parser.parse_args()
    length = S.ENV_DEFAULTS["crafter"]["horizon"] + 1
    rows = []
    for world in args.worlds:
        rows.append({"actions": "uniform random", "world": world,
                     **scores(random_play(world, args.steps, length, args.samples, seed=world))})
    for run_dir in args.run:
        world, plans, starts = run_plans(run_dir, args.samples)
        rows.append({"actions": f"plans of {run_dir}", "world": world, **scores(starts),
                     "plan_bleu4": float(np.mean([p["bleu4"] for p in plans]))})
    json.dump({"machine": machine(), "samples": args.samples, "plan_states": length, "rows": rows},
              open(os.path.join(OUT, "crafter_ceiling.json"), "w"), indent=2)
    lines = [f"# The ceiling of Crafter's plan BLEU-4 ({machine()})", "",
             f"Each plan start ({length} states) executed {args.samples} more times from an exact copy of the real "
             "state with crafter's generator reseeded (`python benchmark/crafter_ceiling.py`).", "",
             "| actions | world | starts | all agree | a sampled outcome | best sentence | constant sentence | "
             "the run's plans |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['actions']} | {r['world']} | {r['starts']} | {100 * r['agree']:.0f}% | {r['sampled_bleu4']:.2f} | "
              f"{r['best_sentence_bleu4']:.2f} | {r['constant_bleu4']:.2f} | "
              f"{format(r['plan_bleu4'], '.2f') if 'plan_bleu4' in r else ''} |" for r in rows]
    open(os.path.join(OUT, "crafter_ceiling.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
