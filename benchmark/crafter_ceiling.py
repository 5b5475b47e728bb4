"""Where a Crafter plan's BLEU-4 goes: chance, reading the posterior, imagination; and the narrator's screen.

Crafter draws from one random generator for what the agent cannot control: cows and zombies wander, spawn and
despawn, a zombie's hit and a skeleton's arrow land at random. So the same actions from the same real state can be
narrated differently. For each plan start this script executes the plan's actions K more times from an exact copy
of the real state with the generator reseeded, and reports, beside the real narration of the execution:
- agree: the share of starts where all K + 1 narrations are one sentence;
- a sampled outcome: mean BLEU-4 of one of the K narrations against the real one (a translator that says one
  correct sample of the dynamics would score this);
- the ceiling: BLEU-4 against the real narration of the BLEU medoid of the K narrations (the one with the highest
  mean BLEU-4 against the other K - 1). It estimates the best a deterministic translator could score knowing the
  true state (the hidden hunger, thirst and fatigue counters included) and the actions. An estimate, not a bound:
  K samples only, and the medoid of K is not the sentence that would score best over all outcomes.
- the best constant sentence (somniloquy's constant_sentence, the medoid of all real narrations) and its score.
Actions: uniform random play (no model: the narrator's screen; a narrator change is kept only if the ceiling
rises and the best constant stays at or below 0.20), and, with --run DIR, the plans of that run's final evaluation
(its greedy actor and the prior's mode replayed exactly: the env is deterministic given its seed). For a run it
also translates the posterior latents of each plan's executed window and plays a random policy in the same world,
and splits the plans' shortfall from 1 in two: reading (1 - posterior windows: the translator and the latents,
with the outcome seen) and imagination (posterior windows - plans), of which chance, what no prediction could
know, is about 1 - ceiling.

Writes benchmark/results/crafter_ceiling.{json,md}. Run from the repository root:
    python benchmark/crafter_ceiling.py [--worlds 0 1 2] [--samples 8] [--run runs/crafter-world0-seed0 ...]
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
            "ceiling_bleu4": float(np.mean(best)), "constant": constant,
            "constant_bleu4": float(np.mean([bleu(constant, r) for r in reals])),
            "constant_share": float(np.mean([r == constant for r in reals])), "distinct": len(set(reals))}


def random_play(world, steps, length, samples, seed):
    """Uniform random actions in consecutive plans of ``length`` states."""
    env, rng, starts = envs.make_env("crafter", world_seed=world), np.random.default_rng(seed), []
    _, info = env.reset(seed=seed)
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


def final_model(run_dir):
    """A finished Crafter run's world model, actor and config (its own world and settings)."""
    path = os.path.join(run_dir, "somniloquy.pt")
    world = S.read_checkpoint(path, "cpu")["settings"]["world_seed"]
    cfg = S.parse_config(["--env", "crafter", "--world-seed", str(world)])
    wm, ckpt, cfg = S.load_world_model(path, cfg, S.ENVS["crafter"], adopt=True, keys=S.ONLINE_KEYS)
    wm.eval().requires_grad_(False)
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    actor.load_state_dict(ckpt["actor"])
    return wm, actor, cfg, ckpt["history"][-1]["env_steps"]


def replayed_starts(env, plans, records, first_seed, samples):
    """Each plan of an evaluation re-executed ``samples`` more times from its real start state: the evaluation's
    episodes replayed action by action from resets seeded as the evaluation's were (the first from ``first_seed``,
    the later ones going on from it)."""
    starts = []
    for episode, record in enumerate(records):
        env.reset(seed=first_seed if episode == 0 else None)
        at = 0  # steps taken in this episode
        for p in [p for p in plans if p["episode"] == episode]:
            for a in record["action"][at + 1:p["start"] + 1]:  # record["action"][t] led to state t
                env.step(int(a))
            at = p["start"]
            if not np.array_equal(env._narrator_state(), record["narrator_state"][at]):
                raise SystemExit(f"the replay of evaluation episode {episode} left its record at step {at}")
            actions = [int(a) for a in record["action"][at + 1:at + 1 + p["steps"]]]
            starts.append((p["narration"], outcomes(env, record["narrator_state"][at], actions, samples,
                                                    seed=1000 + len(starts) * samples)))
    return starts


@torch.no_grad()
def posterior_windows(wm, plans, records, generator):
    """BLEU-4 of the translations of the posterior latents of each plan's executed window (what the model saw, not
    what it imagined) against the plan's narration."""
    feats = [wm.observe(S.to_torch({k: v[None] for k, v in r.items()}, wm.encoder.keys, wm.cfg.device),
                        generator)[0] for r in records]  # (1, T, F) each
    hyps = [S.translate(wm, feats[p["episode"]][:, p["start"]:p["start"] + p["steps"] + 1],
                        torch.tensor([p["steps"] + 1]))[0] for p in plans]
    return float(np.mean(S.scores(hyps, [p["narration"] for p in plans])[0]))


def random_policy(world, episodes, seed):
    """A uniform-random policy's mean return and achievements per episode in the same world."""
    env = envs.make_env("crafter", world_seed=world)
    env.reset(seed=seed)
    records = S.explore(env, episodes * env.max_steps, np.random.default_rng(seed), True, "random policy", episodes)
    return (float(np.mean([r["reward"].sum() for r in records])),
            float(np.mean([len(S.achievements_unlocked(r)) for r in records])))


def analyse(run_dir, samples):
    """A run's final evaluation redone from its model (the same seed: the same plans), with the ceiling of its plans,
    their posterior windows, a random policy's return and the shortfall split of the module docstring."""
    wm, actor, cfg, steps = final_model(run_dir)
    env, seed = envs.make_env("crafter", world_seed=cfg.world_seed), (cfg.seed, 1, steps)  # the final evaluation's
    plans, records = S.evaluate_plans(env, wm, actor, narrators.narrate_crafter, cfg.horizon,
                                      S.plan_lengths_from_continue, seed, episodes=cfg.eval_episodes)
    first_seed = int(S.eval_generators(seed, "cpu")[0].integers(2 ** 31))  # evaluate_plans' first reset seed
    starts = replayed_starts(env, plans, records, first_seed, samples)
    ceiling = scores(starts)
    plan = float(np.mean([p["bleu4"] for p in plans]))
    posterior = posterior_windows(wm, plans, records, S.eval_generators((*seed, 1), "cpu")[1])
    random_return, random_achievements = random_policy(cfg.world_seed, cfg.eval_episodes, seed=cfg.world_seed)
    return {"world": cfg.world_seed, "plan_bleu4": plan, **ceiling, "posterior_bleu4": posterior,
            "return": float(np.mean([r["reward"].sum() for r in records])),
            "random_return": random_return, "random_achievements": random_achievements,
            "shortfall": {"reading": 1 - posterior, "imagination": posterior - plan,
                          "chance": 1 - ceiling["ceiling_bleu4"]}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, nargs="*", default=[0, 1, 2], help="worlds of random play")
    parser.add_argument("--samples", type=int, default=8, help="reseeded executions per plan start")
    parser.add_argument("--steps", type=int, default=3000, help="random-play env steps per world")
    parser.add_argument("--run", nargs="*", default=[], help="finished Crafter run directories")
    args = parser.parse_args()
    torch.set_num_threads(1)
    length = S.ENV_DEFAULTS["crafter"]["horizon"] + 1
    rows = [{"actions": "uniform random", "world": world,
             **scores(random_play(world, args.steps, length, args.samples, seed=world))} for world in args.worlds]
    rows += [{"actions": f"plans of {run_dir}", **analyse(run_dir, args.samples)} for run_dir in args.run]
    json.dump({"machine": machine(), "samples": args.samples, "plan_states": length, "rows": rows},
              open(os.path.join(OUT, "crafter_ceiling.json"), "w"), indent=2)
    lines = [f"# The ceiling of Crafter's plan BLEU-4 ({machine()})", "",
             f"Each plan start ({length} states) executed {args.samples} more times from an exact copy of the real "
             "state with crafter's generator reseeded; the ceiling is the BLEU medoid of those executions scored "
             "against the real one, an estimate of the best any translator could do; the constant is the BLEU-best "
             "constant sentence of the real narrations (`python benchmark/crafter_ceiling.py`).", "",
             "| actions | world | starts | distinct narrations | all agree | a sampled outcome | ceiling | best constant "
             "(share) | posterior windows | the plans |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['actions']} | {r['world']} | {r['starts']} | {r['distinct']} | {100 * r['agree']:.0f}% | "
              f"{r['sampled_bleu4']:.2f} | {r['ceiling_bleu4']:.2f} | {r['constant_bleu4']:.2f} "
              f"({100 * r['constant_share']:.0f}%) | {format(r['posterior_bleu4'], '.2f') if 'plan_bleu4' in r else ''} "
              f"| {format(r['plan_bleu4'], '.2f') if 'plan_bleu4' in r else ''} |" for r in rows]
    lines += ["", "Best constants: " + "; ".join(f"world {r['world']} ({r['actions']}): \"{r['constant']}\""
                                                  for r in rows)]
    open(os.path.join(OUT, "crafter_ceiling.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
