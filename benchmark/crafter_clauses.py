"""Which part of a Crafter plan's sentence is wrong, and is it the translator or the latents? (issue 10)

A narration is a movement clause ("i will walk east", "i will stay in place", "i will keep sleeping") and the
events after its first "and" ("collect wood then come next to a cow"). For a finished run this script replays its
final evaluation (the same seed: the plans it scored) and, for each plan, also translates the posterior latents of
the same real window (what the model saw, not what it imagined). It reports, for plans and for posterior windows,
BLEU-4 and how often each clause is right, and the movement clause's confusions (narration -> translation).

With --retrain-translator N the translator alone is then trained N more updates on the frozen world model's
posterior windows of fresh episodes of the run's own sampled policy (80% of them; the rest held out), and the same
report is made again, with the held-out episodes' window BLEU-4: whether more translator training helps.
With --probe-steps N a linear probe asks whether the posterior latents carry the agent's own last move at all
(``movement_probe``), against the action alone.

Writes benchmark/results/crafter_clauses[-TAG].{json,md}. Run from the repository root:
    python benchmark/crafter_clauses.py runs/crafter-world0-seed0 [--retrain-translator 750 --steps 12000]
    python benchmark/crafter_clauses.py runs/crafter-world0-seed0 --probe-only --probe-steps 10000 --tag probe
"""

import argparse
import collections
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import somniloquy as S  # noqa: E402
from online_runs import machine  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def clauses(sentence):
    """(movement clause, events): a narration split at its first " and "."""
    movement, _, events = sentence.partition(" and ")
    return movement, events


@torch.no_grad()
def plans_with_posteriors(env, wm, actor, cfg):
    """The final evaluation's plans, each with the translation of the posterior latents of its real window."""
    plans, records = S.evaluate_plans(env, wm, actor, S.ENVS["crafter"].narrate, cfg.horizon, S.plan_lengths_from_continue,
                                      (cfg.seed, 1, cfg.env_steps), episodes=cfg.eval_episodes)
    feats = [wm.observe(S.to_torch({k: v[None] for k, v in r.items()}, wm.encoder.keys, cfg.device))[0] for r in records]
    for p in plans:
        n = p["steps"] + 1  # (1, n, F): the window's posterior latents
        window = feats[p["episode"]][:, p["start"]:p["start"] + n]
        p["posterior"] = wm.vocab.decode(wm.translator.greedy(window, torch.tensor([n], device=cfg.device))[0])
    return plans


def clause_report(plans):
    report = {"plans": len(plans)}
    for said in ("plan", "posterior"):
        pairs = [(clauses(p[said]), clauses(p["narration"])) for p in plans]
        report[said] = {"bleu4": float(np.mean([S.sentence_bleu4(p[said], p["narration"]) for p in plans])),
                        "movement_right": float(np.mean([s[0] == n[0] for s, n in pairs])),
                        "events_right": float(np.mean([s[1] == n[1] for s, n in pairs])),
                        "movement_confusions": [[*pair, k] for pair, k in collections.Counter(
                            (n[0], s[0]) for s, n in pairs).most_common(10)]}  # [narrated, translated, count]
    return report


@torch.no_grad()
def policy_episodes(env, wm, actor, steps, seed):
    """Whole episodes of the run's sampled policy, at least ``steps`` steps in all."""
    gen, episodes, total = torch.Generator().manual_seed(seed), [], 0
    f = S.PosteriorFilter(wm, gen)
    while total < steps:
        obs, info = env.reset()
        f.reset(obs)
        ep, done = S.start_episode(obs, info, True), False
        while not done:
            action = int(actor.sample(f.feat, gen))
            obs, reward, terminated, truncated, info = env.step(action)
            S.record_step(ep, obs, action, reward, terminated, info)
            f.step(obs, action)
            done, total = terminated or truncated, total + 1
        episodes.append(S.finish_episode(ep))
    return episodes


def retrain_translator(wm, cfg, episodes, updates, windows=256, lr=3e-4):
    """The translator alone, ``updates`` Adam steps on random posterior windows (1..M states) of ``episodes``."""
    narrate, rng = S.ENVS["crafter"].narrate, np.random.default_rng(0)
    with torch.no_grad():
        feats = torch.nn.utils.rnn.pad_sequence([wm.observe(S.to_torch(
            {k: v[None] for k, v in e.items()}, wm.encoder.keys, cfg.device))[0][0] for e in episodes], batch_first=True)
    # (E, T_max, F): rows past an episode's end are zeros, which no window reads (each window lies inside its episode)
    lengths = np.array([len(e["is_first"]) for e in episodes])
    opt = torch.optim.Adam(wm.translator.parameters(), lr=lr)
    wm.translator.train()
    for _ in range(updates):
        w = S.sample_windows(lengths, windows, cfg.window, rng)  # (W, 3)
        batch, window_lengths = S.gather_windows(feats, w, cfg.window)  # (W, M, F), (W,)
        ids = [wm.vocab.encode(narrate(episodes[e]["narrator_state"][s:s + n]))[:cfg.max_tokens] for e, s, n in w]
        tokens = torch.full((len(ids), max(map(len, ids))), S.narrators.PAD, dtype=torch.long)  # (W, N)
        for i, seq in enumerate(ids):
            tokens[i, :len(seq)] = torch.tensor(seq)
        loss = wm.translator.loss(batch, window_lengths, tokens.to(cfg.device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    wm.translator.eval()
    return loss.item()


MOVES = {(0, 0): "stay", (0, -1): "north", (0, 1): "south", (1, 0): "east", (-1, 0): "west"}


def movement_probe(wm, episodes, cfg, steps=400):
    """Do the posterior latents say the agent's own last move? A linear softmax probe (Adam, full batch, on
    standardised inputs) of the step pos_t - pos_{t-1} (stay / north / south / east / west), trained on 80% of
    ``episodes`` and scored on the rest, from: the action a_{t-1} alone, h_t, z_t, feat_t = (h_t, z_t) (what the
    translator reads), and (feat_{t-1}, feat_t). Accuracy on all steps and on the steps whose action was a move."""
    rows = []
    with torch.no_grad():
        for e in episodes:
            feat = wm.observe(S.to_torch({k: v[None] for k, v in e.items()}, wm.encoder.keys, cfg.device))[0][0]  # (T, F)
            pos = e["narrator_state"][:, S.envs.CRAFTER_STATE["position"]]  # (T, 2)
            move = torch.tensor([list(MOVES).index(tuple(d)) for d in np.clip(np.diff(pos, axis=0), -1, 1).tolist()])
            action = torch.as_tensor(e["action"][1:]).long()  # (T-1,): a_{t-1}, the action that led to x_t
            rows.append((feat[:-1], feat[1:], action, move))
    cut = max(1, len(rows) // 5)
    D = wm.rssm.D
    inputs = {"action a_{t-1} alone": lambda prev, now, a: torch.nn.functional.one_hot(a, wm.actions).float(),
              "h_t": lambda prev, now, a: now[:, :D], "z_t": lambda prev, now, a: now[:, D:],
              "feat_t = (h_t, z_t)": lambda prev, now, a: now,
              "feat_{t-1}, feat_t": lambda prev, now, a: torch.cat([prev, now], -1)}
    def stack(part, make):
        return torch.cat([make(p, n, a) for p, n, a, _ in part]), torch.cat([m for *_, m in part])
    held_moves = torch.cat([m for *_, m in rows[:cut]])
    held_actions = torch.cat([a for _, _, a, _ in rows[:cut]])
    moved_action = (held_actions >= 1) & (held_actions <= 4)  # Crafter's move_left/right/up/down
    result = {"steps_train": int(sum(len(r[3]) for r in rows[cut:])), "steps_held_out": int(len(held_moves)),
              "moves_held_out": {k: int((held_moves == i).sum()) for i, k in enumerate(MOVES.values())},
              "majority": float((held_moves == torch.bincount(held_moves).argmax()).float().mean())}
    torch.manual_seed(0)
    for name, make in inputs.items():
        x, y = stack(rows[cut:], make)
        x_held, _ = stack(rows[:cut], make)
        mean, std = x.mean(0), x.std(0) + 1e-3
        probe = torch.nn.Linear(x.shape[1], len(MOVES))
        opt = torch.optim.Adam(probe.parameters(), lr=1e-2, weight_decay=1e-4)
        for _ in range(steps):
            loss = torch.nn.functional.cross_entropy(probe((x - mean) / std), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            said = probe((x_held - mean) / std).argmax(-1)  # (N,)
        right = said == held_moves  # (N,)
        result[name] = {"accuracy": float(right.float().mean()), "on_move_actions": float(right[moved_action].float().mean())}
        if name == "feat_t = (h_t, z_t)":  # the held-out episodes' moves as this probe says them, episode by episode
            held = [m for *_, m in rows[:cut]]
            result["clause from the probe's moves"] = clause_agreement(held, said.split([len(m) for m in held]), cfg.window)
    return result


STEP = torch.tensor(list(MOVES))  # (5, 2): each move class's (dx, dy)


def clause_agreement(true_moves, said_moves, window):
    """How often a movement clause computed from the probe's per-step moves equals the one from the true moves, over
    every window of ``window`` states (window - 1 moves) of each held-out episode, for two clause designs: today's
    sign of the net displacement ("stay in place" only at exactly 0), and one with a dead zone of one cell per axis."""
    def clauses(moves, dead):
        net = STEP[moves].cumsum(0)  # (T, 2)
        net = torch.cat([torch.zeros(1, 2, dtype=net.dtype), net])  # (T+1, 2): displacement before each step
        d = net[window - 1:] - net[:-(window - 1)]  # (windows, 2)
        return torch.where(d.abs() > dead, d.sign(), 0)  # (windows, 2)
    result = {}
    for dead, design in ((0, "net sign (today)"), (1, "dead zone of 1 cell")):
        same = [(clauses(t, dead) == clauses(s, dead)).all(-1) for t, s in zip(true_moves, said_moves) if len(t) >= window]
        result[design] = float(torch.cat(same).float().mean()) if same else None
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--retrain-translator", type=int, default=0, metavar="N")
    parser.add_argument("--steps", type=int, default=12_000, help="policy steps to retrain the translator on")
    parser.add_argument("--probe-steps", type=int, default=0, help="also probe the posterior latents for the agent's own "
                        "last move on this many steps of the run's policy (0: no probe)")
    parser.add_argument("--probe-only", action="store_true", help="only the probe (needs --probe-steps)")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    path = os.path.join(args.run_dir, "somniloquy.pt")
    if not os.path.isfile(path):
        parser.error(f"no finished Crafter run in {args.run_dir}")
    if args.probe_only and not args.probe_steps:
        parser.error("--probe-only needs --probe-steps")
    t0 = time.time()
    torch.manual_seed(0)  # posterior samples and dropout draw from torch's global generator
    wm, ckpt, cfg = S.load_world_model(path, S.parse_config(["--env", "crafter"]), S.ENVS["crafter"], adopt=True,
                                       keys=S.ONLINE_KEYS)
    wm.eval()
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden).to(cfg.device)
    actor.load_state_dict(ckpt["actor"])
    env = S.ENVS["crafter"].make(cfg)
    result = {"machine": machine(), "run_dir": args.run_dir}
    if not args.probe_only:
        result["run's translator"] = clause_report(plans_with_posteriors(env, wm, actor, cfg))
    if args.retrain_translator:
        episodes = policy_episodes(env, wm, actor, args.steps, cfg.seed)
        cut = max(1, len(episodes) // 5)  # at least one held-out episode, however few --steps gave
        held, train = episodes[:cut], episodes[cut:]
        before = S.posterior_window_scores(wm, held, S.ENVS["crafter"].narrate, cfg.horizon + 1,
                                        S.eval_generators(cfg.seed, cfg.device)[1])[0]  # the same draws before as after
        loss = retrain_translator(wm, cfg, train, args.retrain_translator)
        after = S.posterior_window_scores(wm, held, S.ENVS["crafter"].narrate, cfg.horizon + 1,
                                        S.eval_generators(cfg.seed, cfg.device)[1])[0]
        result["retrained translator"] = {
            "updates": args.retrain_translator, "episodes": len(train), "held_out_episodes": len(held),
            "held_out_posterior_bleu4_before": before, "held_out_posterior_bleu4_after": after, "last_loss": loss,
            **clause_report(plans_with_posteriors(env, wm, actor, cfg))}
    if args.probe_steps:
        result["movement probe"] = movement_probe(wm, policy_episodes(env, wm, actor, args.probe_steps, cfg.seed + 1), cfg)
    result["wall_s"] = round(time.time() - t0)
    name = "crafter_clauses" + (f"-{args.tag}" if args.tag else "")
    json.dump(result, open(os.path.join(OUT, name + ".json"), "w"), indent=1)
    lines = [f"# Crafter plans clause by clause: {args.run_dir}", "", f"{result['machine']}; {result['wall_s']} s", ""]
    if "run's translator" in result:
        lines += ["| translator | translated | BLEU-4 | movement clause right | events right | top movement confusions "
                  "(narration -> said: count) |", "| --- | --- | --- | --- | --- | --- |"]
    for who in ("run's translator", "retrained translator"):
        for said in ("plan", "posterior"):
            if who in result:
                r = result[who][said]
                wrong = "; ".join(f"{n} -> {s}: {k}" for n, s, k in r["movement_confusions"] if n != s)
                lines.append(f"| {who} | {said} | {r['bleu4']:.2f} | {r['movement_right']:.0%} | "
                             f"{r['events_right']:.0%} | {wrong} |")
    if "retrained translator" in result:
        r = result["retrained translator"]
        lines += ["", f"Retrained {r['updates']} updates on {r['episodes']} policy episodes: held-out episodes' "
                      f"posterior-window BLEU-4 {r['held_out_posterior_bleu4_before']:.2f} -> "
                      f"{r['held_out_posterior_bleu4_after']:.2f}."]
    if "movement probe" in result:
        p = result["movement probe"]
        lines += ["", f"Linear probe of the agent's own last move (stay / north / south / east / west) on "
                      f"{p['steps_held_out']} held-out steps of the run's policy ({p['steps_train']} to train on; "
                      f"held-out moves {p['moves_held_out']}; always the commonest: {p['majority']:.0%}):", "",
                  "| probe input | accuracy | on steps whose action was a move |", "| --- | --- | --- |"]
        lines += [f"| {k} | {v['accuracy']:.0%} | {v['on_move_actions']:.0%} |" for k, v in p.items() if isinstance(v, dict)
                  and "accuracy" in v]
        lines += ["", "Movement clause of every held-out window computed from the feat_t probe's moves, same as from "
                      "the true moves: " + ", ".join(f"{k} {v:.0%}" for k, v in p["clause from the probe's moves"].items())]
    open(os.path.join(OUT, name + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
