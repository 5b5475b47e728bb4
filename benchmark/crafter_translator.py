"""Is a finished Crafter run's translator short of data, or are its latents? Retrain only the translator and see.

The plans' shortfall that crafter_ceiling.py calls reading (1 - posterior windows) is the translator and the latents
together. This script tells them apart on a saved run: it freezes the world model and actor, collects fresh
episodes in the run's world (seeds the evaluation does not draw), trains a copy of the translator further on their
windows (lengths 1..16, from its trained weights, Adam at the world model's learning rate) and redoes the final
evaluation with it (the same seed: the same plans, only the sentences change). If the plans rise, the latents carried
what the translator missed.
- data: ``actor``, the run's own final policy (sampled actions, as in training), or ``random`` play;
- latents: ``posterior`` windows, as the translator trains (Algorithm 1 line 14), or ``imagined``, open loop from each
  window's first posterior state with the real actions and the prior's mode, which is what a plan is.
The translator's dropout draws from torch's unseeded generator, so a rerun differs: by 0.00-0.02 in plan BLEU-4 on
most screens, once by 0.21 (world 2, imagined).

Writes benchmark/results/crafter_translator.{json,md}. Run from the repository root:
    python benchmark/crafter_translator.py --runs DIR ... [--screens actor/posterior actor/imagined random/posterior]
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
from crafter_ceiling import final_model, posterior_windows  # noqa: E402
from crafter_plans import skill  # noqa: E402
from online_runs import machine  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def evaluate(env, wm, actor, cfg, seed):
    """The run's final evaluation redone: plan BLEU-4, the BLEU-best constant, the skill, posterior windows."""
    plans, records = S.evaluate_plans(env, wm, actor, narrators.narrate_crafter, cfg.horizon,
                                      S.plan_lengths_from_continue, seed, episodes=cfg.eval_episodes)
    narrations = [p["narration"] for p in plans]
    best = S.constant_sentence(narrations)  # the BLEU medoid: a search over the distinct narrations
    constant = float(np.mean([S.sentence_bleu4(best, n) for n in narrations]))
    plan = float(np.mean([p["bleu4"] for p in plans]))
    posterior = posterior_windows(wm, plans, records, S.eval_generators((*seed, 1), "cpu")[1])
    return {"plan_bleu4": plan, "constant_bleu4": constant, "skill": skill(plan, constant), "posterior_bleu4": posterior}


@torch.no_grad()
def collect(env, wm, actor, data, steps, rng, generator):
    """Whole episodes (the last one cut at ``steps``) and their posterior feats, padded to (E, T, F)."""
    episodes, total = [], 0
    while total < steps:
        obs, info = env.reset(seed=int(rng.integers(2 ** 31)) if not episodes else None)
        belief, done = S.PosteriorFilter(wm, generator).reset(obs), False
        episode = S.start_episode(obs, info, True)
        while not done and total < steps:
            if data == "actor":
                a = int(actor.sample(belief.feat, generator)[0])
            else:
                a = int(rng.integers(env.action_space.n))
            _, done, info = S.env_step(env, belief, a, episode)
            total += 1
        episodes.append(S.finish_episode(episode))
    lengths = np.array([len(e["is_first"]) for e in episodes])
    feats = [wm.observe(S.to_torch({k: v[None] for k, v in e.items()}, wm.encoder.keys, "cpu"), generator)[0][0]
             for e in episodes]  # (T_e, F) each
    feat = torch.zeros(len(episodes), lengths.max(), feats[0].shape[-1])  # (E, T, F)
    action = torch.zeros(len(episodes), lengths.max(), dtype=torch.long)  # (E, T): action[t] led to state t
    states = np.zeros((len(episodes), lengths.max()) + episodes[0]["narrator_state"].shape[1:],
                      episodes[0]["narrator_state"].dtype)  # (E, T, ...)
    for i, (e, f) in enumerate(zip(episodes, feats)):
        feat[i, :len(f)], action[i, :len(f)], states[i, :len(f)] = f, torch.as_tensor(e["action"]), e["narrator_state"]
    return feat, action, states, lengths


def screen(run, data, latents, steps, updates, every, windows):
    """One screen of a loaded run (its model, env, evaluation seed and trained translator's evaluation): rows of
    the re-evaluation before and during translator-only training. The run's own translator is left as it was."""
    wm, actor, cfg, env, seed, baseline = run
    rows = [{"updates": 0, **baseline}]
    rng, generator = np.random.default_rng(12345), torch.Generator().manual_seed(12345)
    feat, action, states, lengths = collect(env, wm, actor, data, steps, rng, generator)
    trained, translator = wm.translator, copy.deepcopy(wm.translator).requires_grad_(True).train()
    opt = torch.optim.Adam(translator.parameters(), lr=cfg.wm_lr)
    M = cfg.window
    for u in range(1, updates + 1):
        w = S.sample_windows(lengths, windows, M, rng)  # (W, 3)
        tokens = torch.as_tensor(S.narrate_windows(narrators.narrate_crafter, wm.vocab, states, w, cfg.max_tokens))
        src, n = S.gather_windows(feat, w, M)  # (W, M, F), (W,)
        if latents == "imagined":
            pos = torch.as_tensor(w[:, 1:2] + np.arange(1, M)).clamp(max=feat.shape[1] - 1)  # (W, M - 1)
            with torch.no_grad():
                src, _ = wm.rssm.imagine(*wm.rssm.split(src[:, 0]), M - 1, action[torch.as_tensor(w[:, :1]), pos],
                                         mode=True)  # (W, M, F)
        loss = translator.loss(src, n, tokens)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if u % every == 0:
            wm.translator = translator.eval()
            rows.append({"updates": u, **evaluate(env, wm, actor, cfg, seed)})
            wm.translator = trained
            translator.train()
        print(f"world {cfg.world_seed} {data}/{latents}: update {u}/{updates}", end="\r", flush=True)
    return {"world": cfg.world_seed, "data": data, "latents": latents, "episodes": len(lengths), "rows": rows}


def load(run_dir):
    """A finished run's frozen model, its world, its final evaluation's seed, and that evaluation redone."""
    wm, actor, cfg, env_steps = final_model(run_dir)
    env, seed = envs.make_env("crafter", world_seed=cfg.world_seed), (cfg.seed, 1, env_steps)
    return wm, actor, cfg, env, seed, evaluate(env, wm, actor, cfg, seed)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="finished Crafter run directories")
    parser.add_argument("--screens", nargs="+", default=["actor/posterior", "actor/imagined"],
                        choices=["actor/posterior", "actor/imagined", "random/posterior", "random/imagined"],
                        help="data/latents to train the translator on")
    parser.add_argument("--steps", type=int, default=4000, help="env steps collected")
    parser.add_argument("--updates", type=int, default=400, help="translator-only updates")
    parser.add_argument("--every", type=int, default=200, help="updates between re-evaluations")
    parser.add_argument("--windows", type=int, default=128, help="windows per update (the Crafter default)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    results = []
    for run_dir in args.runs:
        run = load(run_dir)  # loaded and evaluated once; every screen starts from its trained translator
        for s in args.screens:
            results.append({"run": run_dir, **screen(run, *s.split("/"), args.steps, args.updates, args.every,
                                                     args.windows)})
            print({**results[-1]["rows"][-1], "run": run_dir, "screen": s}, flush=True)
    json.dump({"machine": machine(), **vars(args), "results": results},
              open(os.path.join(OUT, "crafter_translator.json"), "w"), indent=2)
    lines = [f"# A finished run's translator, retrained alone ({machine()})", "",
             f"{args.steps} env steps collected in the run's world; {args.updates} translator-only updates of "
             f"{args.windows} windows; the final evaluation redone (`python benchmark/crafter_translator.py`).", "",
             "| world | data | latents | updates | plan BLEU-4 | BLEU-best constant | skill | posterior windows |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['world']} | {r['data']} | {r['latents']} | {row['updates']} | {row['plan_bleu4']:.3f} | "
              f"{row['constant_bleu4']:.3f} | {row['skill']:.2f} | {row['posterior_bleu4']:.3f} |"
              for r in results for row in r["rows"]]
    open(os.path.join(OUT, "crafter_translator.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
