"""Where does the TVD come from: the world model's dynamics, or the translator? (paper Section 6.3.2 leaves
this open: "whether this is due to the world model being incorrect or the translation being incorrect").

For a trained teleporter run, from the start state, draws many plans with sampled latents (as the TVD
evaluator does) and reads where the blue teleporter sent the agent twice:
  - the world model's own reading: the observation decoder's likelihood of each of the blue teleporter's
    three true landing views (agent entering from below, facing north), taken at the best-matching step
    of the first 8 imagined states; the most likely landing is the model's destination;
  - the translator's reading: the destination its sentence names.
TVD of each against the true 1/3-1/3-1/3, and how often the two readings agree. Both readers are first
checked on real uses of the blue teleporter, where the landing is known: the posterior latents of
(below the teleporter, landed) are read by the decoder and by the translator. Last, the prior's landing
one imagined step from that real state (``one_step_landing``): how many latent groups are random there,
and both readings of the sampled landings. Last, whether the prior's error there is calibration (the wrong mass on
coherent landings) or incoherence (samples that are no single landing), against an ordinary deterministic step as
the control (``coherence_diagnosis``). And how much of a run's headline TVD is the luck of its one final
evaluation: the final model evaluated again with other evaluation seeds (``evaluation_spread``, ``--evals``).
Then the same one-step test at each of the four teleporters (``every_teleporter``), and whether the prior predicts
the coin flips of its own data (``landing_fit``: its odds at real uses held out and, given the run's replay, at
the uses it trained on: the replay.npz a run saves when it finishes, or one named with ``--replays``).

Writes benchmark/results/teleport_diagnosis[-TAG].{json,md}. Run from the repository root after
benchmark/teleport.py:
    python benchmark/teleport_diagnosis.py [RUN_DIR ...] [--plans 600] [--evals 10] [--tag TAG] [--replays FILE ...]
"""

import argparse
import collections
import glob
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import narrators  # noqa: E402
import somniloquy as S  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


# Where the agent stands, and faces, to step onto each teleporter; and the blue landing that region is reached from
# (the start room's only way out is the blue teleporter).
APPROACH = {"blue": ((2, 8), 3), "green": ((2, 5), 3), "left purple": ((4, 7), 3), "right purple": ((6, 8), 3)}
VIA = {"blue": None, "green": "green room", "left purple": "purple room", "right purple": "purple room"}
MOVES = ((1, 0), (0, 1), (-1, 0), (0, -1))  # MiniGrid directions: east, south, west, north


def route(start, goal):
    """The shortest action sequence (0 left, 1 right, 2 forward) from pose ``start`` (x, y, dir) to pose ``goal``
    over open cells, never onto a teleporter or the goal (breadth-first search)."""
    free = {(x, y) for y, row in enumerate(envs.TELEPORT_LAYOUT) for x, c in enumerate(row) if c in ".A"}
    paths, frontier = {start: []}, [start]
    while frontier:
        pose = frontier.pop(0)
        if pose == goal:
            return paths[pose]
        x, y, d = pose
        ahead = (x + MOVES[d][0], y + MOVES[d][1])
        for action, nxt in ((0, (x, y, (d - 1) % 4)), (1, (x, y, (d + 1) % 4)),
                            (2, (*ahead, d) if ahead in free else None)):
            if nxt is not None and nxt not in paths:
                paths[nxt], frontier = paths[pose] + [action], frontier + [nxt]
    raise ValueError(f"no route from {start} to {goal}")


def landing_views(env, name="blue"):
    """The observation right after teleporter ``name`` sends the agent to each destination region."""
    views = {}
    for seed in range(100):
        env.reset(seed=seed)
        u = env.env.unwrapped
        u.agent_pos, u.agent_dir = APPROACH[name]  # in front of the teleporter, facing it
        obs, _, _, _, info = env.step(2)
        views[narrators.REGION_OF[tuple(info["narrator_state"][:2])]] = obs
        if len(views) == len(envs.TELEPORTERS[name][2]):
            return views
    raise RuntimeError(f"the {name} teleporter did not reach all its destinations in 100 seeds")


def view_nll(wm, feats, views):
    """The decoder's NLL of each candidate view at each latent: feats (n, L, F) -> (n, L, V)."""
    n, L, _ = feats.shape
    return torch.stack([wm.decoder.nll(feats, {"image": torch.as_tensor(v["image"])[None, None].expand(n, L, 7, 7, 3),
                                               "direction": torch.full((n, L), int(v["direction"]))})
                        for v in views.values()], -1)


def landing_said(sentence, name="blue"):
    """Where a sentence says teleporter ``name`` led: a region, "no NAME use" or "unreadable"."""
    uses = narrators.read_teleports(sentence)
    if uses is None:
        return "unreadable"
    return next((region for used, region in uses if used == name), f"no {name} use")


def before_teleporter(env, wm, seed, name="blue"):
    """Walk for real from the start (the blue room's corner, facing east) to the pose in front of teleporter
    ``name``, facing it, filtering the posterior along, so the latent is one the world model has seen in training:
    for blue forward and turn left; for the others through the blue teleporter first, from the first seed at or
    after ``seed`` whose blue landing is the region that teleporter stands in. Returns the filter and the
    observation there."""
    for s in range(seed, seed + 100):
        obs, _ = env.reset(seed=s)
        f, u = S.PosteriorFilter(wm).reset(obs), env.env.unwrapped
        legs = [APPROACH["blue"]] + ([] if name == "blue" else [None, APPROACH[name]])  # None: through blue
        for leg in legs:
            actions = [2] if leg is None else route((*u.agent_pos, u.agent_dir), (*leg[0], leg[1]))
            for action in actions:
                obs, _, _, _, info = env.step(action)
                f.step(obs, action)
            if leg is None and narrators.REGION_OF[tuple(u.agent_pos)] != VIA[name]:
                break
        else:
            assert (tuple(u.agent_pos), u.agent_dir) == APPROACH[name]
            return f, obs
    raise RuntimeError(f"the blue teleporter never led to the {VIA[name]} in 100 seeds")


@torch.no_grad()
def readers_on_real_uses(env, wm, views, cfg, uses=60):
    """Accuracy of the decoder's and the translator's reading of the landing, on posterior latents of
    real blue-teleporter uses (start, forward, left, then forward into the teleporter)."""
    names, hits = list(views), {"world_model": 0, "translator": 0}
    for seed in range(uses):
        f, _ = before_teleporter(env, wm, 1000 + seed)
        feats = [f.feat]
        obs, _, _, _, info = env.step(2)
        f.step(obs, 2)
        feats = torch.cat(feats + [f.feat])[None]  # (1, 2, F)
        truth = narrators.REGION_OF[tuple(info["narrator_state"][:2])]
        nll = view_nll(wm, feats[:, 1:], views)[0, 0]  # (3,)
        hits["world_model"] += names[int(nll.argmin())] == truth
        said = narrators.read_teleports(wm.vocab.decode(wm.translator.greedy(feats, torch.tensor([2]))[0]))
        hits["translator"] += bool(said) and said[0] == ("blue", truth)
    return {k: round(v / uses, 3) for k, v in hits.items()}


def tvd(counts, names):
    total = sum(counts.values())
    outcomes = set(counts) | set(names)
    return 0.5 * sum(abs(counts.get(o, 0) / total - (1 / len(names) if o in names else 0.0)) for o in outcomes)


def group_marginals(wm, h, samples=64):
    """Each latent group's marginal under the prior p(z' | h) at states h (n, D): (n, S, K). A mixture's is its
    components' groups weighted; an autoregressive prior's, whose groups hang on the groups drawn before them, is
    counted over ``samples`` draws."""
    if wm.rssm.ar:
        z = wm.rssm.sample_prior(h.repeat_interleave(samples, 0))  # (n*m, S*K) one-hot
        return z.unflatten(0, (len(h), samples)).mean(1).unflatten(-1, (wm.rssm.S, wm.rssm.K))
    weights, logits = wm.rssm.prior(h)  # (n, C), (n, C, S, K)
    return (weights.exp()[..., None, None] * logits.softmax(-1)).sum(1)  # (n, S, K)


def prior_at(wm, h, modes):
    """The prior's log-weights (n, C) and, for each outcome o, its group logits scored at that outcome's modes
    (n, O, S) (teacher-forced where the prior is autoregressive; a mixture's do not depend on them): (n, C, O, S, K)."""
    O = modes.shape[1]
    if not wm.rssm.ar:  # one pass serves every outcome
        weights, logits = wm.rssm.prior(h)  # (n, C), (n, C, S, K)
        return weights, logits[:, :, None].expand(-1, -1, O, -1, -1)
    per = [wm.rssm.prior(h, torch.nn.functional.one_hot(modes[:, o], wm.rssm.K).float().flatten(-2)) for o in range(O)]
    return per[0][0], torch.stack([logits for _, logits in per], 2)


@torch.no_grad()
def one_step_landing(env, wm, views, cfg, plans, name="blue"):
    """The prior's own landing, one step from a real state: posterior in front of teleporter ``name`` facing it,
    h' after "forward", z' sampled from the prior p(z' | h'), ``plans`` times (each from its own sample of
    the posterior, as the TVD evaluator's plans are). Returns how many latent groups are random there (mean
    entropy > 0.3 nats; S independent categoricals can only sample a coherent 3-way landing if one group
    carries it), the decoder's reading of the samples (the most likely of the three true landing views and
    the view before the step) and the translator's reading of the two-step windows (state before, sampled
    landing)."""
    names = list(views)
    f, before = before_teleporter(env, wm, 5, name)
    candidates = {**views, "no teleport": before}  # the prior may also imagine the step did nothing
    z0 = wm.rssm.sample(f.post.expand(plans, -1, -1))  # (n, S*K)
    forward = torch.nn.functional.one_hot(torch.full((plans,), 2), wm.actions).float()  # (n, A)
    h = wm.rssm.step(f.h.expand(plans, -1), z0, forward)  # (n, D)
    probs = group_marginals(wm, h)  # (n, S, K)
    entropy = -(probs * probs.clamp(min=1e-12).log()).sum(-1).mean(0)  # (S,)
    landing = torch.cat([h, wm.rssm.sample_prior(h)], -1)[:, None]  # (n, 1, F)
    nll = view_nll(wm, landing, candidates)[:, 0]  # (n, 4)
    decoder = collections.Counter(list(candidates)[i] for i in nll.argmin(-1).tolist())
    windows = torch.cat([torch.cat([f.h.expand(plans, -1), z0], -1)[:, None], landing], 1)  # (n, 2, F)
    said = collections.Counter(landing_said(wm.vocab.decode(row), name)
                               for row in wm.translator.greedy(windows, torch.full((plans,), 2)))
    return {"random_groups": int((entropy > 0.3).sum()), "groups": wm.rssm.S, "decoder": dict(decoder),
            "tvd_decoder": round(tvd(decoder, names), 3), "translator": dict(said),
            "tvd_translator": round(tvd(said, names), 3)}


@torch.no_grad()
def every_teleporter(env, wm, cfg, plans):
    """One imagined step at each of the four teleporters, from a real state in front of it: the prior's landings
    read by the decoder and by the translator (``one_step_landing``) and their coherence (``coherence``). Where
    the plans of an evaluation lean (the 2-way teleporters), this says whether one step already leans."""
    out = {}
    for name in envs.TELEPORTERS:
        views = landing_views(env, name)
        f, _ = before_teleporter(env, wm, 5, name)
        out[name] = {"one_step": one_step_landing(env, wm, views, cfg, plans, name),
                     "coherence": coherence(wm, f, 2, views, plans)}
    return out


def pose_views(env, poses, name):
    """For each landing of teleporter ``name``, the observation there of an agent facing each of ``poses``' directions
    (n,) (the grid is static; a teleport keeps the direction), batched: a list over the landings of (n, 1, ...)."""
    env.reset(seed=0)  # MiniGrid builds the grid at the first reset: before it, every view is of an empty room
    u, views = env.env.unwrapped, []
    for cell, _ in envs.TELEPORTERS[name][2]:
        per_pose = []
        for d in poses.tolist():
            u.agent_pos, u.agent_dir = cell, int(d)
            per_pose.append(envs.minigrid_obs(u.gen_obs()))
        views.append({k: torch.as_tensor(np.stack([v[k] for v in per_pose]))[:, None] for k in per_pose[0]})
    return views


@torch.no_grad()
def landing_posteriors(env, wm, h, poses, name):
    """q_o = q(z | h, view) of each landing o of teleporter ``name`` at deterministic states h (n, D), the agent
    arriving facing poses' directions (n,): (n, O, S, K) log-probs, in the order of envs.TELEPORTERS[name]."""
    return torch.stack([wm.rssm.logits(wm.rssm.posterior_net(torch.cat([h, wm.encoder(v)[:, 0]], -1)))
                        for v in pose_views(env, poses, name)], 1)


@torch.no_grad()
def landing_odds(wm, h, post, samples=256):
    """The prior's odds over a teleporter's landings at deterministic states h (n, D), given each landing's
    posterior there (``landing_posteriors``, post (n, O, S, K)): ``samples`` prior samples z ~ p(z | h) per state,
    each counted for the landing whose posterior gives it the highest log-probability. Returns (n, O) frequencies."""
    z = wm.rssm.sample_prior(h.repeat_interleave(samples, 0)).unflatten(-1, post.shape[-2:])  # (n*m, S, K) one-hot
    log_q = (z[:, None] * post.repeat_interleave(samples, 0)).sum((-2, -1))  # (n*m, O)
    said = torch.nn.functional.one_hot(log_q.argmax(-1), post.shape[1]).float()  # (n*m, O)
    return said.unflatten(0, (len(h), samples)).mean(1)  # (n, O)


@torch.no_grad()
def component_fit(wm, h, post):
    """Which mixture components carry a teleporter's landings at states h (n, D), given their posteriors post
    (n, O, S, K): for each landing o, the KL from its posterior q_o to the component that fits it best,
    min_c KL(q_o || p_c) (nats: ~1 where a component is that landing, ~10 where every component is a mix of
    landings), and the prior weight of the components that fit o better than any other landing. Returns two lists
    over the landings, means over the states. An autoregressive prior is one component, scored at each landing's own
    modes: about -log p(o | h) where it samples o whole, its weight 1 on the landing it fits best."""
    weights, logits = prior_at(wm, h, post.argmax(-1))  # (n, C), (n, C, O, S, K)
    kl = S.kl_categorical(post[:, None], logits)  # (n, C, O)
    served = torch.nn.functional.one_hot(kl.argmin(-1), post.shape[1]).float()  # (n, C, O)
    return (kl.min(1).values.mean(0).round(decimals=2).tolist(),
            (weights.exp()[..., None] * served).sum(1).mean(0).round(decimals=3).tolist())


@torch.no_grad()
def held_out_uses(env, wm, actor, episodes=200, explore=0.3):
    """Real teleporter uses the run never trained on: ``episodes`` episodes on evaluation seeds training never used,
    acting with the policy from the posterior, a uniform-random action instead with probability ``explore`` (so
    that the teleporters the policy seldom takes are used too). Returns the deterministic state h_t of each use
    step, filtered in context (n, D), and its narrator states (n, 5)."""
    rng, gen = np.random.default_rng(7), torch.Generator().manual_seed(7)
    hs, states = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=20_000 + episode)
        f, done = S.PosteriorFilter(wm, gen).reset(obs), False
        while not done:
            action = int(rng.integers(wm.actions)) if rng.random() < explore else int(actor.sample(f.feat, gen))
            h = wm.rssm.step(f.h, f.z, torch.nn.functional.one_hot(torch.tensor([action]), wm.actions).float())
            obs, _, terminated, truncated, info = env.step(action)
            if info["narrator_state"][3] >= 0:
                hs.append(h), states.append(info["narrator_state"])
            f.step(obs, action)
            done = terminated or truncated
    return torch.cat(hs), torch.as_tensor(np.stack(states))


def replay_uses(wm, replay, T=64):
    """The teleporter uses of a run's own replay, filtered in context as training replays them (chunks of T steps,
    each chunk's first step is_first, so uses there are left out): h_t (n, D) and narrator states (n, 5)."""
    flat = {k: torch.as_tensor(np.asarray(v)) for k, v in replay.items()}
    n = len(flat["action"]) // T * T
    chunk = {k: v[:n].unflatten(0, (-1, T)) for k, v in flat.items()}  # (N, T, ...)
    chunk["is_first"] = chunk["is_first"].clone()
    chunk["is_first"][:, 0] = True
    hs = torch.cat([wm.observe({"obs": {k: chunk[k][i:i + 64] for k in wm.encoder.keys},
                                "action": chunk["action"][i:i + 64], "is_first": chunk["is_first"][i:i + 64]})[1]
                    for i in range(0, len(chunk["action"]), 64)]).flatten(0, 1)  # (n, D)
    use = (flat["narrator_state"][:n, 3] >= 0) & ~chunk["is_first"].flatten()  # (n,)
    return hs[use], flat["narrator_state"][:n][use]


@torch.no_grad()
def landing_fit(env, wm, actor, replay=None):
    """Does the prior predict coin flips it has seen? For each teleporter, the prior's odds over its landings
    (``landing_odds``) at the step of real uses, in context: held out (``held_out_uses``) and, with ``replay`` (a
    run's replay buffer), seen in training (``replay_uses``). A calibrated prior gives the truth at every state:
    the mean TVD of a state's odds from the truth (``per_state_error``; ``perfect_error``: a perfect prior's, from
    as many samples) measures its miscalibration. The prior's probability of the landing that did happen
    (``p_actual``) above the truth's (1/2 or 1/3) on the replay, and not held out, says it memorised its data's draws.
    Returns {teleporter: {"held_out": ..., "replay": ...}}; without an ``actor`` (a world model trained on a fixed
    replay), the replay's only."""
    sets = {**({"held_out": held_out_uses(env, wm, actor)} if actor is not None else {}),
            **({"replay": replay_uses(wm, replay)} if replay else {})}
    out = {}
    for i, (name, (_, _, targets)) in enumerate(envs.TELEPORTERS.items()):
        truth = np.array([p for _, p in targets])
        perfect = np.random.default_rng(0).multinomial(256, truth, size=10_000) / 256  # (10000, O)
        out[name] = {}
        for key, (hs, states) in sets.items():
            at = (states[:, 3] == i).nonzero()[:, 0]
            if len(at) == 0:
                out[name][key] = {"uses": 0}
                continue
            landed = states[at, 4].numpy()
            post = landing_posteriors(env, wm, hs[at], states[at, 2], name)  # (m, O, S, K)
            odds = landing_odds(wm, hs[at], post).numpy()  # (m, O)
            best_kl, weight = component_fit(wm, hs[at], post)
            out[name][key] = {"uses": len(at), "landings": np.bincount(landed, minlength=len(truth)).tolist(),
                              "mean_odds": odds.mean(0).round(3).tolist(),
                              "p_actual": round(float(odds[np.arange(len(at)), landed].mean()), 3),
                              "p_truth": round(float(truth[landed].mean()), 3),
                              "per_state_error": round(float(0.5 * np.abs(odds - truth).sum(-1).mean()), 3),
                              "perfect_error": round(float(0.5 * np.abs(perfect - truth).sum(-1).mean()), 3),
                              "best_component_kl": best_kl, "component_weight": weight}
    return out


def spread_of(rows, teleporters):
    """One reading's headline over further evaluations: each figure, their mean ± std, the perfect model's mean and
    each teleporter's mean."""
    tvds = [r["tvd"] for r in rows]
    return {"tvd": [round(v, 3) for v in tvds], "tvd_mean": round(float(np.mean(tvds)), 3),
            "tvd_std": round(float(np.std(tvds)), 3), "floor_mean": round(float(np.mean([r["floor"] for r in rows])), 3),
            "per_teleporter_mean": {t: round(float(np.mean([r["per_teleporter"][t] for r in rows
                                                               if t in r["per_teleporter"]])), 3) for t in teleporters}}


@torch.no_grad()
def evaluation_spread(env, wm, actor, cfg, evals):
    """The final model's headline TVD over ``evals`` further evaluations (the evaluator of the run, 15 episodes, with
    evaluation seeds the run never used): how far one evaluation's figure moves for one fixed model, beside how far
    a perfect model's moves (its floor); the same with the sentences read as the paper's authors read them."""
    rows = [S.evaluate_tvd(env, wm, actor, cfg, seed=(cfg.seed, 3, i)) for i in range(evals)]
    teleporters = sorted({t for r in rows for t in r["per_teleporter"]})
    landings = S.mean_landing_frequencies([r["landings"] for r in rows])  # pooled frequencies, mean over evaluations
    return {"evals": evals, **spread_of(rows, teleporters),
            "floor_std": round(float(np.std([r["floor"] for r in rows])), 3),
            "authors_reading": spread_of([r["authors_reading"] for r in rows], teleporters),
            "landings_mean": {t: {o: round(p, 3) for o, p in sorted(landings[t].items(), key=lambda kv: -kv[1])}
                              for t in teleporters}}


def read_replay(path):
    """A run's replay buffer: a copy of its resume.pt (written every --checkpoint-every updates, removed when the run
    finishes) or an .npz of the same arrays."""
    if path.endswith(".npz"):
        return dict(np.load(path))
    return {k: v.numpy() for k, v in torch.load(path, map_location="cpu", weights_only=False)["replay"].items()}


def diagnose(run_dir, plans, evals, replay=None):
    env = envs.make_env("teleport")
    path = os.path.join(run_dir, "somniloquy.pt")
    wm, ckpt, cfg = S.load_world_model(path, S.parse_config(["--env", "teleport"]), S.ENVS["teleport"], adopt=True,
                                       keys=S.ONLINE_KEYS)
    wm.eval().requires_grad_(False)
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    actor.load_state_dict(ckpt["actor"])
    views = landing_views(env)
    names = list(views)
    torch.manual_seed(0)
    f = S.PosteriorFilter(wm).reset(env.reset()[0])
    h, z = f.h.expand(plans, -1), wm.rssm.sample(f.post.expand(plans, -1, -1))
    feats, _ = wm.rssm.imagine(h, z, cfg.horizon, actor.sample)  # (n, L+1, F)
    sentences = [wm.vocab.decode(r) for r in wm.translator.greedy(feats, S.plan_lengths_from_continue(wm, feats))]
    nll = view_nll(wm, feats, views)[:, :8]  # (n, 8, 3): each landing view's NLL at each step
    model = [names[i] for i in (nll.flatten(1).argmin(1) % len(names)).tolist()]
    said = [landing_said(s) for s in sentences]
    model_counts, said_counts = collections.Counter(model), collections.Counter(said)
    return {"run_dir": run_dir, "plans": plans, "real_use_accuracy": readers_on_real_uses(env, wm, views, cfg),
            "world_model": dict(model_counts), "translator": dict(said_counts),
            "tvd_world_model": round(tvd(model_counts, names), 3), "tvd_translator": round(tvd(said_counts, names), 3),
            "agreement": round(float(np.mean([m == s for m, s in zip(model, said)])), 3),
            "one_step": one_step_landing(env, wm, views, cfg, plans),
            "coherence": coherence_diagnosis(env, wm, views, plans),
            "final_tvd": final_tvd(run_dir), "spread": evaluation_spread(env, wm, actor, cfg, evals) if evals else None,
            "teleporters": every_teleporter(env, wm, cfg, plans),  # last: the figures above keep their random draws
            "landing_fit": landing_fit(env, wm, actor, read_replay(replay) if replay else None),
            "replay_file": replay}


def final_tvd(run_dir):
    """The headline of the run's own last evaluation (its metrics.jsonl)."""
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    return [r for r in rows if "tvd" in r][-1]["tvd"]


def embed_view(wm, view, n):
    """The encoder's embedding of one observation, repeated: (n, E)."""
    x = {"image": torch.as_tensor(view["image"])[None, None], "direction": torch.tensor([[int(view["direction"])]])}
    return wm.encoder(x)[:, 0].expand(n, -1)


@torch.no_grad()
def coherence(wm, f, action, outcome_views, plans):
    """Calibration or incoherence? One imagined step from the real state of filter ``f`` with ``action``, ``plans``
    times, each from its own posterior sample z_0 (as the evaluators' plans are). For each true outcome view,
    its posterior mode z'* = argmax q(z' | h', view) per latent group; then:
      - groups that differ between the outcomes' modes (for one outcome: 0);
      - coherent: the share of prior samples z' ~ p(z' | h') equal, group by group, to one outcome's mode;
      - joint mass: the prior's probability prod_g p_g(z'*_g) of each outcome's mode (ideal: the outcome's
        probability; their sum is the coherent share the prior gives in expectation);
      - independent: the coherent share that S independent groups with the *right marginals* (each group's
        marginal the mixture of the outcomes' modes, equal weights) would give: what factorised sampling
        costs even when every marginal is right.
    Exact equality in all S groups is rare even at a deterministic step (the control), because groups the
    posterior itself leaves uncertain carry noise, not the outcome. So the same questions are also asked of the
    posteriors' typical sets (``typical``): a prior sample is *typical* of an outcome when the outcome's posterior
    q(z' | h', view) gives it at least the log-probability that 95% of the posterior's own samples reach. A
    perfect prior (an outcome drawn with its probability, then its posterior) scores >= 0.95 by construction;
    the share per outcome says calibration, the rest incoherence; ``typical_independent`` is that share for
    independent groups with the right marginals (each group's marginal the equal mixture of the posteriors).
    Returns those, averaged over the plans' z_0."""
    n, S, K = plans, wm.rssm.S, wm.rssm.K
    z0 = wm.rssm.sample(f.post.expand(n, -1, -1))  # (n, S*K)
    a = torch.nn.functional.one_hot(torch.full((n,), action), wm.actions).float()  # (n, A)
    h = wm.rssm.step(f.h.expand(n, -1), z0, a)  # (n, D)
    post = torch.stack([wm.rssm.logits(wm.rssm.posterior_net(torch.cat([h, embed_view(wm, v, n)], -1)))
                        for v in outcome_views.values()], 1)  # (n, O, S, K) O outcomes' posterior log-probs
    modes = post.argmax(-1)  # (n, O, S)
    weights, logits = prior_at(wm, h, modes)  # (n, C), (n, C, O, S, K)
    sample = wm.rssm.sample_prior(h).unflatten(-1, (S, K)).argmax(-1)  # (n, S)
    coherent = (sample[:, None] == modes).all(-1)  # (n, O)
    index = modes[:, None, :, :, None].expand(-1, logits.shape[1], -1, -1, -1)  # (n, C, O, S, 1)
    per_component = logits.log_softmax(-1).gather(-1, index).sum((-2, -1))  # (n, C, O): log prod_g p_cg(mode_g)
    joint = torch.logsumexp(weights[..., None] + per_component, 1).exp()  # (n, O): the mixture's mass on each mode
    marginal = torch.nn.functional.one_hot(modes, K).float().mean(1)  # (n, S, K): the right marginals, equal weights
    same = (modes[:, :, None] == modes[:, None]).all(-1)  # (n, O, O): outcomes whose modes coincide
    first = ~torch.tril(same, diagonal=-1).any(-1)  # (n, O): each distinct mode counted once
    independent = (marginal.gather(-1, modes.transpose(1, 2)).prod(1) * first).sum(-1)  # (n,)
    differ = (modes != modes[:, :1]).any(1).sum(-1).float()  # (n,)
    return {"outcomes": list(outcome_views), "groups": S, "differing_groups": round(float(differ.mean()), 2),
            "coherent": round(float(coherent.any(-1).float().mean()), 3),
            "coherent_per_outcome": dict(zip(outcome_views, [round(float(c), 3) for c in coherent.float().mean(0)])),
            "joint_mass": dict(zip(outcome_views, [round(float(j), 4) for j in joint.mean(0)])),
            "independent": round(float(independent.mean()), 3), **typical(post, sample, outcome_views)}


def typical(post, sample, outcome_views, references=256, level=0.05):
    """Typical-set coherence (see ``coherence``): post (n, O, S, K) each outcome's posterior log-probs, sample (n, S)
    the prior's samples as class indices."""
    n, O, S, K = post.shape
    def log_q(z):  # z (..., n, S) class indices -> (..., n, O): log q_o(z) of every outcome o
        index = z[..., :, None, :, None].expand(*z.shape[:-1], O, S, 1)  # (..., n, O, S, 1)
        return post.expand(*z.shape[:-2], n, O, S, K).gather(-1, index).squeeze(-1).sum(-1)
    own = torch.distributions.Categorical(logits=post).sample((references,))  # (R, n, O, S): each posterior's own
    own_log_q = torch.stack([log_q(own[:, :, o])[..., o] for o in range(O)], -1)  # (R, n, O)
    floor = own_log_q.quantile(level, dim=0)  # (n, O): 95% of an outcome's own samples reach this
    marginal = post.exp().mean(1)  # (n, S, K): the right marginals, every outcome equally likely
    independent = torch.distributions.Categorical(probs=marginal).sample()  # (n, S)
    ideal = own[0, torch.arange(n), torch.randint(O, (n,))]  # (n, S): an outcome drawn, then its posterior
    hit = {name: log_q(z) >= floor for name, z in (("prior", sample), ("independent", independent), ("ideal", ideal))}
    return {"typical": round(float(hit["prior"].any(-1).float().mean()), 3),
            "typical_per_outcome": dict(zip(outcome_views, [round(float(c), 3) for c in hit["prior"].float().mean(0)])),
            "typical_independent": round(float(hit["independent"].any(-1).float().mean()), 3),
            "typical_ideal": round(float(hit["ideal"].any(-1).float().mean()), 3)}


def coherence_diagnosis(env, wm, views, plans):
    """``coherence`` at the blue teleporter's landing (three outcomes, 1/3 each) and, as the control, at an ordinary
    deterministic step (the first step forward from the start, one outcome)."""
    f, _ = before_teleporter(env, wm, 5)
    landing = coherence(wm, f, 2, views, plans)
    obs, _ = env.reset(seed=5)
    start = S.PosteriorFilter(wm).reset(obs)
    ahead, _, _, _, _ = env.step(2)
    control = coherence(wm, start, 2, {"one step ahead": ahead}, plans)
    return {"landing": landing, "control": control}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="*", help="default: every run of benchmark/teleport.py")
    parser.add_argument("--plans", type=int, default=600)
    parser.add_argument("--tag", default="", help="write teleport_diagnosis-TAG.{json,md} instead")
    parser.add_argument("--evals", type=int, default=10, help="further evaluations of each final model (0: none)")
    parser.add_argument("--replays", nargs="+", default=[], help="each run's replay, in the order of the runs: a copy "
                        "of its resume.pt taken before it finished, an .npz, or - for none (default: the replay.npz "
                        "in the run directory, where the run saved one)")
    args = parser.parse_args()
    if args.replays and len(args.replays) != len(args.run_dirs):
        parser.error(f"--replays names {len(args.replays)} files for {len(args.run_dirs)} runs")
    missing = [f for f in args.replays if f != "-" and not os.path.isfile(f)]
    if missing:
        parser.error(f"--replays: no such file: {', '.join(missing)}")
    name = "teleport_diagnosis" + (f"-{args.tag}" if args.tag else "")
    run_dirs = args.run_dirs or sorted(glob.glob(os.path.join("runs", "benchmark-teleport", "*")))
    run_dirs = [d for d in run_dirs if os.path.isfile(os.path.join(d, "somniloquy.pt"))]
    if not run_dirs:
        parser.error("no trained run found: run benchmark/teleport.py first, or name run directories")
    replays = {d: os.path.join(d, "replay.npz") for d in run_dirs if os.path.isfile(os.path.join(d, "replay.npz"))}
    replays.update(zip(args.run_dirs, args.replays))  # a replay named wins; - for none
    results = [diagnose(d, args.plans, args.evals, None if replays.get(d, "-") == "-" else replays[d])
               for d in run_dirs]
    os.makedirs(OUT, exist_ok=True)
    json.dump(results, open(os.path.join(OUT, name + ".json"), "w"), indent=2)
    lines = ["# Blue teleporter from the start state: the world model's landing vs the translator's", "",
             f"{args.plans} plans with sampled latents per run; truth 1/3 each (green room, middle corridor, "
             "purple room).", "",
             "| run | readers right on 60 real uses: decoder, translator | world model (decoder) | TVD | translator "
             "| TVD | readings agree |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        acc = r["real_use_accuracy"]
        lines.append(f"| {r['run_dir']} | {acc['world_model']:.2f}, {acc['translator']:.2f} | "
                     f"{r['world_model']} | {r['tvd_world_model']:.3f} | "
                     f"{r['translator']} | {r['tvd_translator']:.3f} | {r['agreement']:.2f} |")
    lines += ["", "One step from a real state below the blue teleporter: the prior's landing sampled "
              f"{args.plans} times.", "",
              "| run | random latent groups at the landing | decoder's reading | TVD | translator's reading | TVD |",
              "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        o = r["one_step"]
        lines.append(f"| {r['run_dir']} | {o['random_groups']} of {o['groups']} | {o['decoder']} | "
                     f"{o['tvd_decoder']:.3f} | {o['translator']} | {o['tvd_translator']:.3f} |")
    lines += ["", "Calibration or incoherence: one imagined step, the prior's samples against the posterior modes of "
              "the true outcome views (`coherence`); control: an ordinary deterministic step forward from the "
              "start.", "",
              "| run | step | latent groups differing between outcomes | coherent samples | with right "
              "marginals, independent groups | prior's joint mass on each outcome's mode | typical of an outcome: "
              "prior (per outcome) | independent groups | perfect prior |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for step in ("landing", "control"):
            c = r["coherence"][step]
            mass = ", ".join(f"{k} {v:.3f}" for k, v in c["joint_mass"].items())
            lines.append(f"| {r['run_dir']} | {step} | {c['differing_groups']:.1f} of "
                         f"{c['groups']} | {c['coherent']:.3f} | {c['independent']:.3f} | {mass} | {c['typical']:.3f} ("
                         + ", ".join(f"{v:.3f}" for v in c["typical_per_outcome"].values())
                         + f") | {c['typical_independent']:.3f} | {c['typical_ideal']:.3f} |")
    if args.evals:
        lines += ["", f"One final model, {args.evals} more evaluations (15 episodes each, evaluation seeds the run never "
                  "used): how much of a run's headline is the evaluation's luck.", "",
                  "| run | its final evaluation | further evaluations: mean ± std (range) | perfect model: mean ± std | "
                  "per teleporter (mean) | the same, sentences read as the paper's authors read them: mean ± std "
                  "(perfect model), per teleporter |", "| --- | --- | --- | --- | --- | --- |"]
        for r in results:
            sp, au = r["spread"], r["spread"]["authors_reading"]
            lines.append(f"| {r['run_dir']} | {r['final_tvd']:.3f} | {sp['tvd_mean']:.3f} ± {sp['tvd_std']:.3f} "
                         f"({min(sp['tvd']):.3f}-{max(sp['tvd']):.3f}) | {sp['floor_mean']:.3f} ± {sp['floor_std']:.3f}"
                         f" | {', '.join(f'{k} {v:.2f}' for k, v in sp['per_teleporter_mean'].items())} | "
                         f"{au['tvd_mean']:.3f} ± {au['tvd_std']:.3f} ({au['floor_mean']:.3f}), "
                         f"{', '.join(f'{k} {v:.2f}' for k, v in au['per_teleporter_mean'].items())} |")
        truth = {t: ", ".join(f"{narrators.REGION_OF[cell]} {p:.2f}" for cell, p in targets)
                 for t, (_, _, targets) in envs.TELEPORTERS.items()}
        lines += ["", "Where each teleporter's TVD comes from: the regions its uses were said to lead to (frequencies "
                  "pooled over an evaluation's plans, mean of the further evaluations; None: unreadable), and their "
                  "TVD from the truth: with thousands of plans, the model's own error more than the evaluation's "
                  "luck.", "", "| run | teleporter | truth | said | TVD |", "| --- | --- | --- | --- | --- |"]
        for r in results:
            tvds = S.tvd_of_frequencies(r["spread"]["landings_mean"])
            for t, said in r["spread"]["landings_mean"].items():
                lines.append(f"| {r['run_dir']} | {t} | {truth[t]} | "
                             + ", ".join(f"{o} {p:.2f}" for o, p in said.items()) + f" | {tvds[t]:.3f} |")
            mean = np.mean(list(tvds.values()))
            lines.append(f"| {r['run_dir']} | **mean over teleporters** | | | **{mean:.3f}** |")
    lines += ["", "One imagined step at each teleporter, from a real state in front of it (reached by a real walk, "
              f"through the blue teleporter for the others), {args.plans} prior samples: the share typical of each "
              "true outcome (perfect prior: 0.95 in all, split as the truth), and the decoder's and the translator's "
              "reading of the samples; beside it the plans' reading of that teleporter in the further evaluations.",
              "", "| run | teleporter | typical of an outcome (per outcome) | decoder's reading | TVD | translator's "
              "reading | TVD | plans, further evaluations: TVD |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        plan_tvds = S.tvd_of_frequencies(r["spread"]["landings_mean"]) if r["spread"] else {}
        for t, d in r["teleporters"].items():
            c, o = d["coherence"], d["one_step"]
            lines.append(f"| {r['run_dir']} | {t} | {c['typical']:.3f} ("
                         + ", ".join(f"{k} {v:.3f}" for k, v in c["typical_per_outcome"].items())
                         + f") | {o['decoder']} | {o['tvd_decoder']:.3f} | {o['translator']} | "
                         f"{o['tvd_translator']:.3f} | {f'{plan_tvds[t]:.3f}' if t in plan_tvds else ''} |")
    lines += ["", "Does the prior predict coin flips it has seen? At the step of real uses, filtered in context, the "
              "prior's odds over the landings (256 prior samples a state, each counted for the landing whose posterior "
              "gives it the highest log-probability, `landing_fit`): held out, 200 episodes on seeds training never "
              "used, the policy acting with 30% random actions; seen in training, the uses in the run's own replay. "
              "Per-state error: the mean TVD of a state's odds from the truth (a perfect prior's from as many samples "
              "in brackets); p(landing that happened) against the truth's; per landing, the KL from its posterior to "
              "the component that fits it best (nats: ~1 where a component is that landing) and the weight of the "
              "components nearest it.", "",
              "| run | teleporter | uses (landings) | mean odds | per-state error (perfect) | p(landing that happened) "
              "(truth) | best component's KL | its weight |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        for t, d in r["landing_fit"].items():
            for key, u in d.items():
                lines.append(f"| {r['run_dir']} | {t}, {key.replace('_', ' ')} | {u['uses']} | " + (
                    f"({', '.join(map(str, u['landings']))}) {', '.join(f'{p:.2f}' for p in u['mean_odds'])} | "
                    f"{u['per_state_error']:.3f} ({u['perfect_error']:.3f}) | "
                    f"{u['p_actual']:.3f} ({u['p_truth']:.3f}) | "
                    f"{', '.join(f'{k:.1f}' for k in u['best_component_kl'])} | "
                    f"{', '.join(f'{w:.2f}' for w in u['component_weight'])} |" if u["uses"] else " | | | | |"))
    open(os.path.join(OUT, name + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
