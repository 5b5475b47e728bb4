"""Tests of what DreamerV3 / Somniloquy ports get wrong, and a smoke test of the command line.

Run: python -m pytest -q
"""

import contextlib
import copy
import io
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
import torch.nn.functional as F

if os.environ.get("PYTEST_XDIST_WORKER"):  # two workers on two cores: one thread each, their subprocesses too
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"

import envs
import narrators
import somniloquy as S
from narrators import BABYAI_VOCAB, BOS, EOS, PAD, narrate_babyai

TINY = ["--explore-steps", "400", "--updates", "4", "--log-every", "2", "--eval-windows", "16",
        "--heldout-episodes", "2", "--deter", "32", "--stoch", "4", "--classes", "4", "--hidden", "32",
        "--d-model", "32", "--heads", "2", "--enc-layers", "1", "--dec-layers", "1", "--ff", "32", "--batch", "4",
        "--seq-len", "16", "--max-tokens", "24"]
TINY_POLICY = ["--policy-updates", "2", "--eval-every", "1", "--eval-episodes", "2", "--imag-batch", "4",
               "--horizon", "6"]


def tiny_config(*extra):
    return S.parse_config(TINY + list(extra))


def tiny_translator(feat=10, vocab=12, max_tokens=24):
    return S.Translator(feat, vocab, d_model=32, heads=2, enc_layers=1, dec_layers=1, ff=32, max_tokens=max_tokens)


def tiny_world_model(env_name="babyai", *extra):
    cfg = tiny_config("--env", env_name, *extra)
    spec = S.ENVS[env_name]
    return S.make_world_model(spec, spec.make(cfg), cfg), cfg


# --- math ------------------------------------------------------------------------------------------------

def test_symlog_two_hot_round_trip():
    x = torch.tensor([-1234.5, -3.0, -0.2, 0.0, 0.7, 5.0, 99.0, 1e5])
    assert torch.allclose(S.symexp(S.symlog(x)), x, rtol=1e-5)
    weights = S.two_hot(x)  # (8, 255)
    assert torch.allclose(weights.sum(-1), torch.ones(8))
    assert ((weights > 0).sum(-1) <= 2).all()
    # decoding the two-hot weights as if they were probabilities gives x back
    assert torch.allclose(S.two_hot_decode(torch.log(weights + 1e-30)), x, rtol=1e-4, atol=1e-4)


def test_reward_head_starts_at_zero():
    head = S.TwoHotHead(8, 16)
    assert torch.allclose(head.predict(torch.randn(5, 8)), torch.zeros(5), atol=1e-6)


def test_two_hot_head_learns_a_target_value_itself():
    torch.manual_seed(0)
    head, feat = S.TwoHotHead(8, 16), torch.randn(32, 8)
    opt = torch.optim.Adam(head.parameters(), lr=3e-2)
    for _ in range(150):
        opt.zero_grad()
        head.loss(feat, torch.full((32,), 3.0)).mean().backward()
        opt.step()
    assert torch.allclose(head.predict(feat), torch.tensor(3.0), atol=0.1)  # 3, not symlog(3) = 1.39


def test_lambda_return_by_hand():
    lam, gamma = 0.5, 0.9
    reward = torch.tensor([0.0, 1.0, 2.0])  # r_1 = 1 arrives in s_1, r_2 = 2 in s_2
    cont = torch.tensor([1.0, 1.0, 0.0])  # s_2 is terminal
    value = torch.tensor([10.0, 20.0, 30.0])
    R1 = 2.0 + gamma * 0.0 * ((1 - lam) * 30.0 + lam * 30.0)  # = 2
    R0 = 1.0 + gamma * 1.0 * ((1 - lam) * 20.0 + lam * R1)  # = 1 + 0.9 * (10 + 1) = 10.9
    out = S.lambda_return(reward, cont, value, lam=lam, gamma=gamma)
    assert torch.allclose(out, torch.tensor([R0, R1]))
    # no terminal state: the last return bootstraps from the critic, and lambda != 1 - lambda tells them apart
    lam, value = 0.8, torch.tensor([10.0, 20.0, 30.0, 40.0])
    R2 = 3.0 + gamma * (0.2 * 40.0 + 0.8 * 40.0)  # R_L = v_L = 40: 3 + 36 = 39
    R1 = 2.0 + gamma * (0.2 * 30.0 + 0.8 * R2)  # 2 + 0.9 * 37.2 = 35.48
    R0 = 1.0 + gamma * (0.2 * 20.0 + 0.8 * R1)  # 1 + 0.9 * 32.384 = 30.1456
    out = S.lambda_return(torch.tensor([0.0, 1.0, 2.0, 3.0]), torch.ones(4), value, lam=lam, gamma=gamma)
    assert torch.allclose(out, torch.tensor([R0, R1, R2]))


def tiny_rssm(kind, stoch=4, classes=5, uniform_prior=True, **kw):
    """A tiny RSSM: DreamerV3's ("dreamerv3") or the mixture prior of one component ("mixture", which must be the
    same model). ``uniform_prior``: the prior net's output layer zeroed, so the prior is uniform whatever h."""
    args = (6, 3)
    sizes = dict(deter=8, stoch=stoch, classes=classes, hidden=8, **kw)
    rssm = S.MixturePriorRSSM(*args, **sizes, components=1) if kind == "mixture" else S.RSSM(*args, **sizes)
    if uniform_prior:
        torch.nn.init.zeros_(rssm.prior_net[-1].weight), torch.nn.init.zeros_(rssm.prior_net[-1].bias)
    return rssm


def group_prior(rssm, h):
    """The prior's log-probabilities of the S groups (..., S, K); a one-component mixture's of its component."""
    prior = rssm.prior(h)
    return prior[1][..., 0, :, :] if isinstance(prior, tuple) else prior


KINDS = ["dreamerv3", "mixture"]


@pytest.mark.parametrize("kind", KINDS)
def test_free_bits_clip_small_kl_and_pass_large_kl(kind):
    rssm, h = tiny_rssm(kind), torch.zeros(1, 1, 8)
    uniform = torch.full((2, 3, 4, 5), -math.log(5))  # the prior itself: KL 0, clipped up to the free bits
    dyn, rep = rssm.kl_losses(uniform.clone().requires_grad_(), h.expand(2, 3, -1), free_bits=1.0)
    assert dyn.item() == pytest.approx(1.0) and rep.item() == pytest.approx(1.0)
    post = torch.zeros(1, 1, 4, 5)
    post[..., 0] = 10.0
    post = post.log_softmax(-1)  # nearly one-hot posterior against a uniform prior: KL ~ 4 * log 5 > 1
    dyn, _ = rssm.kl_losses(post, h, free_bits=1.0)
    assert dyn.item() > 1.0
    dyn.backward()
    assert rssm.prior_net[-1].bias.grad.abs().sum() > 0
    rssm.zero_grad()
    near = (post.exp() * 0.01).log_softmax(-1).requires_grad_()  # KL below the free bits: no gradient
    dyn, rep = rssm.kl_losses(near, h, free_bits=1.0)
    (dyn + rep).backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in rssm.prior_net.parameters())
    assert near.grad is None or near.grad.abs().sum() == 0


@pytest.mark.parametrize("kind", KINDS)
def test_kl_balancing_trains_the_prior_with_l_dyn_the_posterior_with_l_rep_and_clips_each_step(kind):
    torch.manual_seed(0)
    rssm = tiny_rssm(kind, uniform_prior=False)
    h, raw_post = torch.randn(2, 3, 8), torch.randn(2, 3, 4, 5, requires_grad=True)
    post = raw_post.log_softmax(-1)  # normalised, as RSSM.log_probs gives them
    dyn, rep = rssm.kl_losses(post, h, free_bits=0.0)
    prior = group_prior(rssm, h)  # (2, 3, 4, 5), a different prior at every step
    kl = (post.exp() * (post - prior)).sum((-2, -1)).mean()  # KL(post || prior) by its definition
    assert dyn.item() == pytest.approx(kl.item(), rel=1e-5) and rep.item() == pytest.approx(kl.item(), rel=1e-5)
    prior_params = list(rssm.prior_net.parameters())
    for loss, trained, frozen in ((dyn, prior_params, [raw_post]), (rep, [raw_post], prior_params)):
        grads = torch.autograd.grad(loss, trained + frozen, retain_graph=True, allow_unused=True)
        assert sum(g.abs().sum() for g in grads[:len(trained)] if g is not None) > 0  # L_dyn trains the prior ...
        assert all(g is None or g.abs().sum() == 0 for g in grads[len(trained):])  # ... and not the posterior
    # free bits clip each step's KL, then average: steps of KL 0 and ~6 nats give (1 + 6) / 2, not max(3, 1)
    post = torch.zeros(1, 2, 4, 5)
    post[0, 1, :, 0] = 10.0  # step 1 nearly one-hot against the uniform prior; step 0 equal to it
    post = post.log_softmax(-1)
    uniform = tiny_rssm(kind)
    big = S.kl_categorical(post[0, 1], torch.full((4, 5), -math.log(5))).item()
    dyn, rep = uniform.kl_losses(post, torch.zeros(1, 2, 8), free_bits=1.0)
    assert big > 2.5 and dyn.item() == pytest.approx((1.0 + big) / 2) and rep.item() == pytest.approx((1.0 + big) / 2)


def test_a_prior_mixture_samples_coherent_outcomes_and_its_kl_bound_is_exact_for_one_component():
    torch.manual_seed(0)
    rssm = S.MixturePriorRSSM(6, 3, deter=8, stoch=4, classes=3, hidden=8, unimix=0.0, components=2)
    torch.nn.init.zeros_(rssm.prior_net[-1].weight)
    outcomes = torch.tensor([[0, 1, 2, 0], [2, 2, 1, 1]])  # two outcomes spread over all 4 groups
    with torch.no_grad():  # equal weights, each component one outcome
        rssm.prior_net[-1].bias.copy_(torch.cat([torch.zeros(2), 50.0 * F.one_hot(outcomes, 3).float().flatten()]))
    z = rssm.sample_prior(torch.zeros(4000, 8)).unflatten(-1, (4, 3)).argmax(-1)  # (4000, 4)
    coherent = (z[:, None] == outcomes).all(-1)  # (4000, 2)
    assert coherent.any(-1).all() and coherent.float().mean(0).tolist() == pytest.approx([0.5, 0.5], abs=0.03)
    independent = S.RSSM(6, 3, deter=8, stoch=4, classes=3, hidden=8, unimix=0.0)  # the same marginals, one component
    torch.nn.init.zeros_(independent.prior_net[-1].weight)
    with torch.no_grad():
        independent.prior_net[-1].bias.copy_(torch.log(F.one_hot(outcomes, 3).float().mean(0) + 1e-9).flatten())
    z = independent.sample_prior(torch.zeros(4000, 8)).unflatten(-1, (4, 3)).argmax(-1)
    assert (z[:, None] == outcomes).all(-1).any(-1).float().mean() < 0.15  # mostly chimeras: 2 * (1/2)^4 = 1/8
    likelier, likeliest = copy.deepcopy(rssm), copy.deepcopy(independent)
    with torch.no_grad():  # the mode: the likelier component's outcome; DreamerV3's, each group's likeliest class
        likelier.prior_net[-1].bias[:2] = torch.tensor([0.0, 1.0])
        likeliest.prior_net[-1].bias.copy_(torch.log(torch.tensor([[0.2, 0.5, 0.3]] * 4)).flatten())
    assert likelier.prior_mode(torch.zeros(3, 8)).unflatten(-1, (4, 3)).argmax(-1).tolist() == [[2, 2, 1, 1]] * 3
    assert likeliest.prior_mode(torch.zeros(3, 8)).tolist() == [[0.0, 1.0, 0.0] * 4] * 3
    post, logits = torch.randn(5, 4, 3).log_softmax(-1), torch.randn(5, 4, 3).log_softmax(-1)
    assert torch.allclose(S.MixturePriorRSSM.kl(post, torch.zeros(5, 1), logits[:, None]), S.kl_categorical(post, logits))
    weights, both = rssm.prior(torch.zeros(5, 8))  # (5, 2), (5, 2, 4, 3)
    assert weights.exp().sum(-1).tolist() == pytest.approx([1.0] * 5) and both.shape == (5, 2, 4, 3)
    target = both[:, 0].detach().clone()  # the posterior is component 0: the bound's KL is ~ log 2
    assert rssm.kl(target, weights, both).tolist() == pytest.approx([np.log(2)] * 5, abs=1e-3)
    # one component: the same model as DreamerV3's RSSM with the same weights, the same two losses and gradients
    torch.manual_seed(1)
    one, plain = tiny_rssm("mixture", uniform_prior=False), tiny_rssm("dreamerv3")
    state, last = one.state_dict(), f"prior_net.{len(one.prior_net) - 1}"
    for key in (last + ".weight", last + ".bias"):
        state[key] = state[key][1:]  # the one log-weight first, then the groups' logits
    plain.load_state_dict(state)
    h, post = torch.randn(2, 3, 8), torch.randn(2, 3, 4, 5).log_softmax(-1)
    for free_bits in (0.0, 5.0):
        losses = [torch.stack(m.kl_losses(post, h, free_bits)) for m in (one, plain)]
        assert torch.allclose(*losses, atol=1e-5)
    grads = [torch.autograd.grad(m.kl_losses(post, h, 0.0)[0], m.prior_net[0].weight)[0] for m in (one, plain)]
    assert torch.allclose(*grads, atol=1e-6) and grads[0].abs().sum() > 0


# --- RSSM ------------------------------------------------------------------------------------------------

def test_is_first_resets_h_z_and_previous_action():
    torch.manual_seed(0)
    cfg = tiny_config()
    rssm = S.RSSM(6, 3, cfg.deter, cfg.stoch, cfg.classes, cfg.hidden)
    T = 5
    embed = torch.randn(2, T, 6)
    embed[1, :2] = torch.randn(2, 6)  # different history before the episode start at t=2
    embed[1, 2:] = embed[0, 2:]
    action = torch.nn.functional.one_hot(torch.tensor([[0, 1, 2, 0, 1], [2, 2, 0, 0, 1]]), 3).float()
    is_first = torch.zeros(2, T, dtype=torch.bool)
    is_first[:, 0] = is_first[:, 2] = True
    h, _, _ = rssm.observe(embed, action, is_first)
    # the action stored with x_2 differs between rows (0 vs 2); a reset must ignore it
    assert torch.allclose(h[0, 2], h[1, 2])
    fresh_h, _, _ = rssm.observe(embed[:1, 2:], action[:1, 2:], is_first[:1, 2:] | (torch.arange(3) == 0))
    assert torch.allclose(fresh_h[0, 0], h[0, 2], atol=1e-6)
    assert not torch.allclose(h[0, 1], h[1, 1])


def test_the_posterior_filter_carries_its_state_between_steps_and_matches_observe():
    torch.manual_seed(0)
    wm, cfg = tiny_world_model("babyai", "--unimix", "0")
    env = envs.make_env("babyai")
    obs0, _ = env.reset()
    obs1, *_ = env.step(2)
    for net in (wm.rssm.posterior_net, wm.rssm.prior_net):  # deterministic latents: one class each, so no draws
        with torch.no_grad():
            net[-1].weight.zero_(), net[-1].bias.copy_(torch.tensor([50.0] + [0.0] * (cfg.classes - 1)).repeat(cfg.stoch))
    f = S.PosteriorFilter(wm).reset(obs0)
    f.step(obs1, 2)
    fresh = S.PosteriorFilter(wm).reset(obs1)
    assert not torch.allclose(f.h, fresh.h)  # a step goes on from h_0, z_0 and the action, it does not restart
    chunk = {**{k: np.stack([obs0[k], obs1[k]])[None] for k in wm.encoder.keys}, "action": np.array([[0, 2]]),
             "is_first": np.array([[True, False]])}
    _, h, _ = wm.observe(S.to_torch(chunk, wm.encoder.keys, "cpu"))  # (1, 2, D): the replay's pass, same two steps
    assert torch.allclose(f.h, h[:, 1], atol=1e-5) and torch.allclose(fresh.h, S.PosteriorFilter(wm).reset(obs1).h)


# --- replay windows --------------------------------------------------------------------------------------

def test_windows_never_cross_an_episode_start_and_cover_every_step():
    rng = np.random.default_rng(0)
    is_first = rng.random((8, 64)) < 0.05
    is_first[:, 0] = True
    windows = S.cut_windows(is_first, 32, rng)
    covered = np.zeros_like(is_first, dtype=int)
    for b, start, length in windows:
        assert 1 <= length <= 32
        assert not is_first[b, start + 1:start + length].any()
        covered[b, start:start + length] += 1
    assert (covered == 1).all()
    assert len(set(windows[:, 2])) > 10  # varied lengths


def test_replay_chunks_start_with_is_first():
    replay = S.Replay()
    for i in range(3):
        replay.add_episode({"is_first": np.array([True] + [False] * 9), "x": np.arange(10) + 10 * i})
    chunk = replay.sample(50, 4, np.random.default_rng(0))
    assert chunk["is_first"][:, 0].all()
    assert (np.diff(chunk["x"], axis=1) == 1).all()  # consecutive steps


def test_replay_growing_arrays_keep_every_episode_in_order():
    replay, rng, episodes = S.Replay(), np.random.default_rng(0), []
    for _ in range(300):  # past the first capacity (1024 steps) several times
        n = int(rng.integers(1, 20))
        ep = {"is_first": np.r_[True, np.zeros(n - 1, bool)], "image": rng.integers(0, 9, (n, 7, 7, 3)).astype(np.uint8)}
        episodes.append(ep), replay.add_episode(ep)
    assert len(replay) == sum(len(e["is_first"]) for e in episodes)
    for key in ("is_first", "image"):
        expected = np.concatenate([e[key] for e in episodes])
        assert replay.flat[key].dtype == expected.dtype and (replay.flat[key] == expected).all()


# --- BabyAI environment and narrator ---------------------------------------------------------------------

def test_babyai_fixed_layout_no_reward_no_termination():
    env = envs.make_env("babyai", 100)
    obs, info = env.reset()
    assert obs["image"].shape == (7, 7, 3) and env.action_space.n == 3
    assert list(info["narrator_state"][:3]) == [6, 6, 0]  # agent at (6, 6) facing east
    first = obs["image"].copy()
    steps = 0
    for _ in range(200):
        obs, reward, terminated, truncated, _ = env.step(2)
        steps += 1
        assert reward == 0.0 and not terminated
        if truncated:
            break
    assert steps == 64
    assert (env.reset()[0]["image"] == first).all()
    assert narrators.babyai_goals(env.objects()) == sorted(
        ["go to the red key", "go to the yellow key", "go to the green ball", "go to the purple key",
         "go to the blue ball", "go to the purple box", "go to the red box"])


TO_THE_PURPLE_BOX, THEN_TO_THE_RED_BOX = [0, 0, 2, 2, 1], [1, 2, 0]  # layout 100, from the start pose


class ScriptedActor:
    """An actor that plays a fixed list of actions (then turns left), whatever it sees."""

    def __init__(self, actions):
        self.actions = iter(actions)

    def sample(self, feat, generator=None):
        return torch.full(feat.shape[:1], next(self.actions, 0))


def test_real_success_of_a_sequence_is_minigrids_verifier_in_order():
    wm, _ = tiny_world_model("babyai")
    env, path = envs.make_env("babyai", 100), TO_THE_PURPLE_BOX + THEN_TO_THE_RED_BOX
    box_then_box, wrong_order = (("purple", "box"), ("red", "box")), (("red", "box"), ("purple", "box"))
    for goal, success in ((box_then_box, 1), (wrong_order, 0), (box_then_box[1:], 1), (box_then_box[:1], 1)):
        assert S.evaluate_policy(env, wm, ScriptedActor(path), goal, len(path), 1, seed=0) == success, goal
    _, info = env.reset()
    states = [info["narrator_state"]] + [env.step(a)[-1]["narrator_state"] for a in path]
    assert np.flatnonzero(envs.babyai_goal_reached(states, box_then_box)).tolist() == [8]  # the same test on states
    assert not envs.babyai_goal_reached(states, wrong_order).any()
    three = (*box_then_box, ("blue", "ball"))  # minigrid's BeforeInstr nested: (a then b) then c
    then_to_the_blue_ball = [0, 2, 2, 1, 2, 2, 2, 1]
    for goal, success in ((three, 1), ((three[1], three[0], three[2]), 0)):
        assert S.evaluate_policy(env, wm, ScriptedActor(path + then_to_the_blue_ball), goal, 16, 1, seed=0) == success


def test_goal_sequences_are_parsed_and_what_the_narrator_cannot_say_refused():
    babyai = S.ENVS["babyai"]
    for typed in ("go to the red key, then go to the blue ball", "Go to the red key then go to the blue ball.",
                  '"go to the red key,then go to the blue ball"'):
        goal, error = S.check_goal(S.parse_config(["--goal", typed]), babyai)
        assert (goal, error) == ("go to the red key then go to the blue ball", None)
        assert narrators.parse_babyai_goal(goal) == (("red", "key"), ("blue", "ball"))
    three = "go to the red key then go to the blue ball then go to the purple box"
    assert S.check_goal(S.parse_config(["--goal", three]), babyai)[0] == three
    for typed, problem in (("go to the red key then go to the grey ball", "clause 2 of 2: the narrator can never say "
                                                                           "'go to the grey ball' in layout 100"),
                           ("go to the red key then", "clause 2 of 2"),
                           ("go to the red key and then go to the blue ball", "clause 1 of 2"),
                           ("go to the red key then go to the blue ball then go to the red key", "twice"),
                           (" then ".join(["go to the red key", "go to the blue ball", "go to the red box",
                                           "go to the green ball"]), "4 clauses")):
        goal, error = S.check_goal(S.parse_config(["--goal", typed]), babyai)
        assert goal is None and problem in error and "this layout offers: go to the blue ball" in error, error


def test_a_sequence_is_entailed_by_its_clauses_in_order_with_visits_between():
    goal = S.goal_word_ids(BABYAI_VOCAB, (("red", "key"), ("blue", "ball")), "cpu")
    said = ["i will move around and go to the red key then go to the blue ball",  # in order
            "i will move around and go to the red key then go to the red box then go to the blue ball",  # a visit between
            "i will move around and go to the blue ball then go to the red key",  # out of order
            "i will move around and go to the red key",  # the last clause missing
            "i will move around and go to the blue ball then go to the red key then go to the blue ball"]  # in order later
    ids = [BABYAI_VOCAB.encode(s)[1:] for s in said]
    padded = torch.full((len(ids), max(map(len, ids))), PAD)
    for i, seq in enumerate(ids):
        padded[i, :len(seq)] = torch.tensor(seq)
    assert S.entails(padded, goal).tolist() == [True, True, False, False, True]


def test_first_hit_reward_of_a_sequence_lands_where_its_last_clause_is_first_said():
    def words(n):  # prefix length -> sentence: the key from 2 latents on, then the ball from 4 on
        return "i will move around" + " and go to the red key" * (n >= 2) + " then go to the blue ball" * (n >= 4)

    class Says:
        def greedy(self, feats, lengths, goal=None):
            seqs = [[BABYAI_VOCAB.encode(words(int(n)))[1:] for n in row] for row in lengths.view(len(feats), -1)]
            out = torch.full((len(seqs), len(seqs[0]), 20), PAD)
            for r, row in enumerate(seqs):
                for p, seq in enumerate(row):
                    out[r, p, :len(seq)] = torch.tensor(seq)
            return out
    goal = S.goal_word_ids(BABYAI_VOCAB, (("red", "key"), ("blue", "ball")), "cpu")
    reward, cont = S.translation_reward(types.SimpleNamespace(translator=Says()), stub_feats(2, 6), goal)
    assert reward.tolist() == [[0, 0, 0, 1, 0, 0]] * 2  # s_3: the prefix of 4 latents says the ball after the key
    assert cont.tolist() == [[1, 1, 1, 0, 0, 0]] * 2
    first = S.translation_reward(types.SimpleNamespace(translator=Says()), stub_feats(2, 6), goal[:1])[0]
    assert first.tolist() == [[0, 1, 0, 0, 0, 0]] * 2  # the first clause alone: s_1


def test_scripted_path_to_the_purple_box():
    env = envs.make_env("babyai", 100)
    _, info = env.reset()
    states = [info["narrator_state"]]
    for action in [0, 0, 2, 2, 1]:  # left, left (face west), forward x2 to (4, 6), right (face north)
        states.append(env.step(action)[-1]["narrator_state"])
    states = np.array(states)
    assert envs.babyai_goal_reached(states, [("purple", "box")]).tolist() == [False] * 5 + [True]
    assert narrate_babyai(states) == "i will move around and go to the purple box"
    assert "go to the purple box" not in narrate_babyai(states[:-1])


def row(x, y, d, obj=None):
    """A narrator state: agent at (x, y) facing d, with obj = (colour, type) in front (default: nothing)."""
    color, kind = obj or ("red", "empty")
    return [x, y, d, envs.OBJECT_TO_IDX[kind], envs.COLOR_TO_IDX[color]]


def test_narrator_on_scripted_trajectories():
    ball, key = ("blue", "ball"), ("red", "key")
    assert narrate_babyai([row(1, 1, 0)]) == "i will stay still"
    assert narrate_babyai([row(1, 1, 0), row(1, 1, 0)]) == "i will stay still"
    assert narrate_babyai([row(1, 1, 0), row(1, 1, 1)]) == "i will turn in place"
    assert narrate_babyai([row(1, 1, 0), row(2, 1, 0)]) == "i will move around"
    assert narrate_babyai([row(1, 1, 0, ball)]) == "i will stay still and go to the blue ball"
    # objects are listed once each, in the order they were first faced
    states = [row(1, 1, 0), row(1, 1, 1, ball), row(1, 1, 2), row(1, 1, 1, ball), row(1, 2, 1, key),
              row(1, 2, 2), row(1, 2, 1, key), row(1, 1, 1, ball)]
    assert narrate_babyai(states) == "i will move around and go to the blue ball then go to the red key"


def test_tokenizer_round_trip():
    sentence = "i will move around and go to the blue ball then go to the purple box"
    ids = BABYAI_VOCAB.encode(sentence)
    assert ids[0] == BOS and ids[-1] == EOS and PAD not in ids
    assert BABYAI_VOCAB.decode(ids) == sentence
    assert BABYAI_VOCAB.decode(ids[1:] + [PAD, 5, 6]) == sentence  # everything after EOS is dropped


def test_goals_as_people_type_them_become_the_narrators_words():
    for typed in ("Go to the BLUE ball.", "  go to the blue ball!  ", '"go to the blue ball"', "go to  the blue ball?"):
        assert narrators.normalise(typed) == "go to the blue ball"
        cfg = S.parse_config(["--goal", typed])
        assert S.check_goal(cfg, S.ENVS["babyai"]) == ("go to the blue ball", None)
    goal, error = S.check_goal(S.parse_config(["--goal", " "]), S.ENVS["babyai"])
    assert goal is None and "--goal is empty" in error and "go to the red key" in error


def test_goal_parsing():
    assert narrators.parse_babyai_goal("Go to the blue ball") == (("blue", "ball"),)
    for bad in ("go to the blue dragon", "fetch the blue ball", "go to the ball"):
        with pytest.raises(ValueError):
            narrators.parse_babyai_goal(bad)


# --- translator ------------------------------------------------------------------------------------------

class ScriptedHead(torch.nn.Module):
    """Stands in for the translator's output layer: word 3 for every sentence, then EOS at call ``stop``."""

    def __init__(self, vocab, stop):
        super().__init__()
        self.vocab, self.stop, self.calls = vocab, stop, 0

    def forward(self, x):  # x (R, P, d)
        logits = torch.zeros(*x.shape[:-1], self.vocab)
        logits[..., EOS if self.calls == self.stop else 3] = 1.0
        self.calls += 1
        return logits


def test_greedy_decoding_stops_when_every_sentence_has_ended():
    translator = tiny_translator().eval()
    translator.head = ScriptedHead(12, stop=2)
    out = translator.greedy(torch.randn(3, 5, 10), torch.tensor([5, 2, 1]))
    assert translator.head.calls == 3  # not max_tokens - 1: it stopped once every sentence said EOS
    assert out.tolist() == [[3, 3, EOS]] * 3


def test_prefix_decoding_equals_decoding_each_prefix_alone():
    torch.manual_seed(0)
    translator = tiny_translator(max_tokens=10).eval()
    plans = torch.randn(2, 6, 10)
    lengths = torch.tensor([[2, 6, 1], [3, 5, 6]])  # (R, P): P prefixes of each plan
    together = translator.greedy(plans, lengths)  # (R, P, n)
    for r in range(2):
        for p in range(3):
            n = int(lengths[r, p])
            alone = translator.greedy(plans[r:r + 1, :n], lengths[r, p:p + 1])[0]
            assert together[r, p, :len(alone)].tolist() == alone.tolist()
            assert (together[r, p, len(alone):] == PAD).all()


class ChancyEnd(torch.nn.Module):
    """Wraps a translator's output layer: EOS whenever a hash of the sentence's state says so, so that sentences end
    after different numbers of words, each as it would alone."""

    def __init__(self, head):
        super().__init__()
        self.head = head

    def forward(self, x):  # x (..., d)
        logits = self.head(x)
        logits[..., EOS] = 100 * ((1e3 * x[..., 0]).sin() - 0.8)
        return logits


def test_sentences_of_many_lengths_decode_each_as_it_would_alone():
    torch.manual_seed(0)
    translator = tiny_translator(max_tokens=16).eval()
    translator.head = ChancyEnd(translator.head)
    plans, lengths = torch.randn(6, 8, 10), torch.randint(1, 9, (6, 4))  # (R, P): 24 sentences
    together = translator.greedy(plans, lengths)  # (R, P, n)
    assert len(set((together != PAD).sum(-1).flatten().tolist())) >= 6  # finished rows leave the batch
    for r in range(6):
        for p in range(4):
            alone = translator.greedy(plans[r:r + 1], lengths[r, p:p + 1])[0]
            assert together[r, p, :len(alone)].tolist() == alone.tolist()
            assert (together[r, p, len(alone):] == PAD).all()


def test_kv_cache_decoding_matches_full_recompute():
    torch.manual_seed(0)
    translator = tiny_translator(max_tokens=8).eval()
    feats, lengths = torch.randn(4, 6, 10), torch.tensor([6, 3, 1, 4])
    out = translator.greedy(feats, lengths)
    tokens = torch.full((4, 1), BOS)
    for _ in range(out.shape[1]):  # no cache: rerun the whole prefix every step
        nxt = translator(feats, lengths, tokens)[:, -1].argmax(-1, keepdim=True)
        tokens = torch.cat([tokens, nxt], 1)
    ended = torch.cumsum(tokens[:, 1:] == EOS, 1) - (tokens[:, 1:] == EOS).long() > 0
    assert (out == tokens[:, 1:].masked_fill(ended, PAD)).all()


def test_translations_in_chunks_are_those_of_one_call_and_score_against_their_narrations():
    torch.manual_seed(0)
    wm, _ = tiny_world_model("babyai")
    wm.eval()
    feats, lengths = torch.randn(7, 5, wm.feat_size), torch.tensor([5, 3, 1, 4, 2, 5, 1])
    whole = S.translate(wm, feats, lengths)
    assert whole == [wm.vocab.decode(ids) for ids in wm.translator.greedy(feats, lengths)]
    assert S.translate(wm, feats, lengths, chunk=3) == whole and len(whole) == 7
    said = ["i will move around and go to the blue ball", "i will stay still", "i will turn in place"]
    narrated = ["i will move around and go to the blue ball", "i will stay still and go to the red key",
                "i will turn in place"]
    bleu, exact = S.scores(said, narrated)
    assert exact.tolist() == [True, False, True] and bleu[0] == pytest.approx(1.0)
    assert bleu.tolist() == pytest.approx([S.sentence_bleu4(h, r) for h, r in zip(said, narrated)])


def test_a_save_is_whole_or_not_at_all_arrays_as_npz_anything_else_by_torch(tmp_path, monkeypatch):
    arrays = {"is_first": np.array([True, False]), "image": np.arange(12, dtype=np.uint8).reshape(2, 2, 3)}
    S.save_atomic(arrays, str(tmp_path / "replay.npz"))
    loaded = np.load(tmp_path / "replay.npz")
    assert set(loaded.files) == set(arrays) and all(np.array_equal(loaded[k], v) for k, v in arrays.items())
    S.save_atomic({"x": torch.ones(2)}, str(tmp_path / "model.pt"))
    assert sorted(os.listdir(tmp_path)) == ["model.pt", "replay.npz"]  # no temporary file, no ".npz.npz"

    def killed(*args, **kwargs):  # torch.save(obj, file), np.savez_compressed(file, **arrays): killed half-way
        next(a for a in args if hasattr(a, "write")).write(b"half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed)
    monkeypatch.setattr(np, "savez_compressed", killed)
    for obj, name in (({"x": torch.zeros(2)}, "model.pt"), ({"is_first": np.array([True])}, "replay.npz")):
        with pytest.raises(KeyboardInterrupt):
            S.save_atomic(obj, str(tmp_path / name))
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["model.pt", "replay.npz"]  # the previous files kept, whole
    assert torch.equal(torch.load(tmp_path / "model.pt")["x"], torch.ones(2))
    assert np.array_equal(np.load(tmp_path / "replay.npz")["image"], arrays["image"])


def test_translator_loss_buckets_equal_one_padded_batch():
    torch.manual_seed(0)
    translator = tiny_translator().eval()
    feats, lengths = torch.randn(6, 7, 10), torch.tensor([7, 2, 5, 1, 3, 6])
    tokens = torch.tensor([[BOS, 3, 4, 5, EOS, PAD], [BOS, 3, EOS, PAD, PAD, PAD], [BOS, 3, 4, 5, 6, EOS],
                           [BOS, EOS, PAD, PAD, PAD, PAD], [BOS, 7, 8, EOS, PAD, PAD], [BOS, 9, EOS, PAD, PAD, PAD]])
    one = translator.loss(feats, lengths, tokens, buckets=1)
    assert translator.loss(feats, lengths, tokens, buckets=3).item() == pytest.approx(one.item(), rel=1e-5)


def babyai_replay(steps, rng):
    replay = S.Replay()
    for ep in S.explore(envs.make_env("babyai"), steps, rng, rewarded=False):
        replay.add_episode(ep)
    return replay


def world_model_batch(wm, cfg, replay, rng):
    """A replayed 2 x 16 chunk as world_model_loss takes it: the batch, its translation windows and their tokens."""
    chunk = replay.sample(2, 16, rng)
    windows = S.cut_windows(chunk["is_first"], cfg.window, rng)
    tokens = torch.as_tensor(S.narrate_windows(narrate_babyai, wm.vocab, chunk["narrator_state"], windows,
                                               cfg.max_tokens))
    return S.to_torch(chunk, wm.encoder.keys, "cpu"), windows, tokens


def test_translator_loss_is_each_next_tokens_cross_entropy_summed_per_sentence():
    torch.manual_seed(0)
    tr = tiny_translator().eval()
    feats, lengths = torch.randn(3, 5, 10), torch.tensor([5, 3, 1])
    tokens = torch.tensor([[BOS, 5, 6, 7, EOS], [BOS, 8, EOS, PAD, PAD], [BOS, 9, 10, EOS, PAD]])
    logp = tr(feats, lengths, tokens[:, :-1]).log_softmax(-1)  # (3, 4, V): the token after each of tokens 0..3
    expected = -sum(logp[w, n, tokens[w, n + 1]] for w in range(3) for n in range(4) if tokens[w, n + 1] != PAD) / 3
    assert tr.loss(feats, lengths, tokens).item() == pytest.approx(expected.item(), rel=1e-5)


def test_windows_gather_the_latents_and_narrate_the_states_of_the_same_steps():
    feat = (100 * torch.arange(2)[:, None, None] + torch.arange(6)[None, :, None]).float()  # (B=2, T=6, 1): 100 b + t
    windows = np.array([[0, 1, 3], [1, 4, 2], [1, 0, 1]])  # (row, start, length)
    got, lengths = S.gather_windows(feat, windows, max_len=4)
    assert got[0, :3, 0].tolist() == [1, 2, 3] and got[1, :2, 0].tolist() == [104, 105] and got[2, 0, 0] == 100
    assert lengths.tolist() == [3, 2, 1]
    states = 100 * np.arange(2)[:, None] + np.arange(6)[None, :] + 3  # stand-in narrator states, step ids + 3
    vocab = types.SimpleNamespace(encode=lambda words: [int(w) for w in words.split()])
    tokens = S.narrate_windows(lambda window: " ".join(map(str, window)), vocab, states, windows, max_tokens=10)
    assert tokens.tolist() == [[4, 5, 6], [107, 108, PAD], [103, PAD, PAD]]  # the same steps as the latents


def test_detached_translator_sends_no_gradient_into_the_rssm():
    rng = np.random.default_rng(0)
    replay = babyai_replay(100, rng)
    for detach in (False, True):
        wm, cfg = tiny_world_model("babyai", *(["--detach-translator"] if detach else []))
        _, metrics, _ = S.world_model_loss(wm, *world_model_batch(wm, cfg, replay, rng))
        metrics["loss/trans"].backward()
        grad = wm.rssm.gru.linear.weight.grad
        assert (grad is None or grad.abs().sum() == 0) == detach


def test_the_world_model_loss_scores_a_mixture_prior_by_its_bound_and_trains_its_outcome_weights():
    rng = np.random.default_rng(0)
    wm, cfg = tiny_world_model("babyai", "--prior-components", "3", "--free-bits", "0")  # 1 nat would clip it
    assert type(wm.rssm) is S.MixturePriorRSSM and wm.rssm.C == 3
    batch, windows, tokens = world_model_batch(wm, cfg, babyai_replay(100, rng), rng)
    torch.manual_seed(1)
    _, metrics, _ = S.world_model_loss(wm, batch, windows, tokens)
    torch.manual_seed(1)
    _, h, post = wm.observe(batch)  # the same draws
    bound = wm.rssm.kl(post, *wm.rssm.prior(h)).mean()  # (B, T) -> the mixture's KL bound, averaged
    assert metrics["loss/dyn"].item() == pytest.approx(bound.item(), rel=1e-5)
    metrics["loss/dyn"].backward()
    assert wm.rssm.prior_net[-1].weight.grad[:3].abs().sum() > 0  # the outcome weights p(c | h) learn


@pytest.mark.parametrize("prior", [[], ["--prior-components", "2"]], ids=["dreamerv3", "mixture"])
def test_mixed_precision_computes_products_in_bfloat16_and_distributions_in_float32(prior):
    rng = np.random.default_rng(0)
    wm, cfg = tiny_world_model("babyai", "--precision", "bf16", *prior)
    wm.eval()  # no dropout: both passes below see the same network
    batch, windows, tokens = world_model_batch(wm, cfg, babyai_replay(100, rng), rng)
    torch.manual_seed(0)
    _, full, _ = S.world_model_loss(wm, batch, windows, tokens)
    ac = S.ActorCritic(wm.feat_size, wm.actions, cfg)
    torch.manual_seed(0)
    with S.mixed_precision(cfg):
        _, mixed, _ = S.world_model_loss(wm, batch, windows, tokens)
        feat, h, post = wm.observe(batch)
        priors = wm.rssm.prior(h)  # log-probabilities; a mixture's, log-weights and log-probabilities
        priors = list(priors) if isinstance(priors, tuple) else [priors]
        assert wm.rssm.gru.linear(torch.zeros(1, wm.rssm.gru.linear.in_features)).dtype == torch.bfloat16
        assert wm.rssm.prior_net(h).dtype == torch.bfloat16  # the products are bfloat16 ...
        outputs = [feat, h, post, *priors, wm.rssm.sample_prior(h), *wm.rssm.kl_losses(post, h, cfg.free_bits),
                   wm.decoder.nll(feat, batch["obs"]), wm.reward(feat),
                   wm.continues(feat), ac.actor.log_probs(feat), ac.critic(feat),
                   wm.translator(feat[:, :5], torch.tensor([5, 3]), tokens[:2, :4])]
    assert all(x.dtype == torch.float32 for x in outputs)  # ... the distributions float32
    for key, value in full.items():  # the same losses, to bfloat16's precision
        assert mixed[key].dtype == torch.float32 and mixed[key].item() == pytest.approx(value.item(), rel=0.05), key


# --- command line ----------------------------------------------------------------------------------------

def run_cli(*args, cwd):
    return subprocess.run([sys.executable, os.path.abspath("somniloquy.py"), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def run_main(*args, cwd):
    """``run_cli`` inside this process: a fresh interpreter costs ~4 s (torch, and the dynamo that Adam imports), a
    refusal milliseconds and a tiny run seconds. Each environment's first run, the killed runs and one of two runs
    that must agree stay real processes. An exception that would print a traceback fails the test."""
    out, err, here, sigterm = io.StringIO(), io.StringIO(), os.getcwd(), signal.getsignal(signal.SIGTERM)
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = S.main(list(args))
            except SystemExit as e:  # argparse's refusals
                code = e.code
    finally:
        os.chdir(here)
        signal.signal(signal.SIGTERM, sigterm)
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def test_smoke_command_line_trains_saves_reuses_and_refuses(tmp_path):
    run_dir = str(tmp_path / "run")
    first = run_cli(*TINY, "--run-dir", run_dir, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "translation exact match" in first.stdout and "held-out windows" in first.stdout
    for name in ("world_model.pt", "wm_metrics.jsonl", "wm_losses.png", "wm_report.json"):
        assert os.path.exists(os.path.join(run_dir, name))
    lines = open(os.path.join(run_dir, "wm_metrics.jsonl")).read().splitlines()
    assert [json.loads(line)["updates"] for line in lines] == [2, 4]
    report = json.load(open(os.path.join(run_dir, "wm_report.json")))
    for kind in ("posterior", "prior"):  # exact match by window length, and the windows it missed
        assert 0 < len(report[kind]["exact_match_by_length"]) <= 4
        assert set(report[kind]["exact_match_by_length"]) <= {"1-8", "9-16", "17-24", "25-32"}
        assert all(e["translation"] != e["narration"] and 1 <= e["length"] <= 32 for e in report[kind]["errors"])
    again = run_main(*TINY, "--run-dir", run_dir, cwd=tmp_path)
    assert again.returncode == 0 and "reusing the world model" in again.stdout
    goal = run_main(*TINY, *TINY_POLICY, "--goal", "go to the blue ball", "--run-dir", run_dir, cwd=tmp_path)
    assert goal.returncode == 0, goal.stderr
    assert "reusing the world model" in goal.stdout and "said before acting" in goal.stdout
    assert goal.stdout.strip().splitlines()[-1].startswith("real success ")
    policy_dir = os.path.join(run_dir, "policy-go_to_the_blue_ball-translation")
    for name in ("policy.pt", "policy_metrics.jsonl", "success.png", "report.json", "plans.png"):
        assert os.path.exists(os.path.join(policy_dir, name))
    rows = [json.loads(line) for line in open(os.path.join(policy_dir, "policy_metrics.jsonl"))]
    assert [r["update"] for r in rows] == [1, 2] and all("real_success" in r for r in rows)
    explicit = run_main(*TINY_POLICY, "--goal", "go to the red key", "--reward", "naive",
                        "--world-model", os.path.join(run_dir, "world_model.pt"), cwd=tmp_path)
    assert explicit.returncode == 0, explicit.stderr
    assert os.path.exists(os.path.join(run_dir, "policy-go_to_the_red_key-naive", "report.json"))
    sequence = run_main(*TINY_POLICY, "--goal", "Go to the red key, then go to the blue ball", "--reward", "extrinsic",
                        "--world-model", os.path.join(run_dir, "world_model.pt"), cwd=tmp_path)
    assert sequence.returncode == 0 and "reusing the world model" in sequence.stdout, sequence.stderr
    assert sequence.stdout.strip().splitlines()[-1].startswith("real success ")
    report = json.load(open(os.path.join(run_dir, "policy-go_to_the_red_key_then_go_to_the_blue_ball-extrinsic",
                                         "report.json")))
    assert report["goal"] == "go to the red key then go to the blue ball" and 0 <= report["real_success"] <= 2
    alone = tmp_path / "alone"  # a world model copied without the replay its extrinsic baseline learns from
    alone.mkdir()
    shutil.copy(os.path.join(run_dir, "world_model.pt"), alone)
    refused = run_main(*TINY_POLICY, "--goal", "go to the red key", "--reward", "extrinsic",
                       "--world-model", str(alone / "world_model.pt"), cwd=tmp_path)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr and "replay.npz" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and sorted(os.listdir(alone)) == ["world_model.pt"]
    before = sorted(os.listdir(run_dir))
    other = run_main(*TINY, "--deter", "48", "--run-dir", run_dir, cwd=tmp_path)
    assert other.returncode == 2 and "--deter 32" in other.stderr and "Traceback" not in other.stderr
    assert sorted(os.listdir(run_dir)) == before


@pytest.mark.parametrize("args", [["--env", "atari"], ["--updates", "0"], ["--d-model", "30", "--heads", "4"],
                                  ["--explore-steps", "abc"], ["--env", "teleport", "--goal", "go to the blue ball"],
                                  ["--env", "teleport", "--tvd-plans", "0"],
                                  ["--env", "teleport", "--prior-components", "0"],
                                  ["--env", "teleport", "--env-steps", "1000", "--prefill", "2000"],
                                  ["--world-model", os.path.abspath(__file__)]])  # a file that is no checkpoint
def test_bad_input_exits_2_without_traceback_or_files(tmp_path, args):
    result = run_main(*args, "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "error" in result.stderr
    assert not result.stderr.startswith("usage") or result.stderr.startswith("usage: somniloquy.py")  # not pytest
    assert not os.path.exists(tmp_path / "run")


def test_prefix_encoding_equals_encoding_the_prefix_alone():
    torch.manual_seed(0)
    translator = tiny_translator().eval()
    plan = torch.randn(1, 8, 10)
    whole, prefix = translator.encode(plan), translator.encode(plan[:, :3])
    assert torch.allclose(whole[:, :3], prefix, atol=1e-5)


# --- language goal -> reward (Section 5.1, Algorithm 2) ---------------------------------------------------

GOAL = "go to the blue ball"
GOAL_IDS = [torch.tensor(BABYAI_VOCAB.encode(GOAL)[1:-1])]  # one clause


def test_exact_match_by_window_length_quarters():
    exact = np.array([True, False, True, True, False, True])
    by = S.by_window_length(exact, [1, 8, 9, 16, 25, 32], 32)
    assert by == {"1-8": 0.5, "9-16": 1.0, "25-32": 0.5}  # no window of 17-24 steps: no entry
    missed = S.missed_windows(["a b", "c d", "e f"], ["a b", "c x", "e y"], [3, 9, 30], at_most=1)
    assert missed == [{"narration": "c x", "translation": "c d", "length": 9}]  # right ones left out, then cut


def test_entailment_is_a_substring_test_on_words():
    ids = [BABYAI_VOCAB.encode(s)[1:] for s in ("i will move around and go to the blue ball",
                                                 "i will move around and go to the blue box",
                                                 "i will stay still")]
    padded = torch.full((3, max(map(len, ids))), PAD)
    for i, seq in enumerate(ids):
        padded[i, :len(seq)] = torch.tensor(seq)
    assert S.entails(padded, GOAL_IDS).tolist() == [True, False, False]
    assert S.entails(padded[:, :3], GOAL_IDS).tolist() == [False, False, False]


def test_first_hit_reward_and_continues():
    hit = torch.tensor([[0, 0, 1, 1, 0], [0, 0, 0, 0, 0], [0, 1, 0, 1, 1]], dtype=torch.bool)
    reward, cont = S.first_hit_reward(hit)
    assert reward.tolist() == [[0, 0, 1, 0, 0], [0, 0, 0, 0, 0], [0, 1, 0, 0, 0]]
    assert cont.tolist() == [[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]]


class StubTranslator:
    """Says the goal phrase for a prefix of plan b once it holds at least reach[b] latents; a plan's latents all
    hold its index b (stub_feats), so a plan is known wherever it sits in a batch."""

    def __init__(self, reach):
        self.reach, self.calls = reach, []

    def greedy(self, feats, lengths, goal=None):
        self.calls.append(tuple(lengths.shape))
        grid = lengths.view(len(feats), -1)  # (R, P)
        yes = BABYAI_VOCAB.encode("i will move around and " + GOAL)[1:]
        no = BABYAI_VOCAB.encode("i will move around")[1:]
        out = torch.full((*grid.shape, len(yes)), PAD)
        for r in range(grid.shape[0]):
            for p in range(grid.shape[1]):
                seq = yes if grid[r, p] >= self.reach[int(feats[r, 0, 0])] else no
                out[r, p, :len(seq)] = torch.tensor(seq)
        return out.squeeze(1) if lengths.dim() == 1 else out


def stub_model(reach):
    return types.SimpleNamespace(translator=StubTranslator(reach))


def stub_feats(plans, length):
    return torch.arange(plans, dtype=torch.float32)[:, None, None].expand(plans, length, 4)  # (B, L+1, 4)


def test_translation_reward_on_a_stub_translator():
    wm = stub_model(reach=[3, 99, 1])  # row 0: prefix s_0..s_2 (3 latents) first says the goal
    reward, cont = S.translation_reward(wm, stub_feats(3, 5), GOAL_IDS)  # B=3, L=4
    assert wm.translator.calls == [(3, 4)]  # every prefix s_{0:t+1}, t = 1..L, in one call
    assert reward.tolist() == [[0, 0, 1, 0, 0], [0, 0, 0, 0, 0], [0, 1, 0, 0, 0]]
    assert cont.tolist() == [[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]]
    wm = stub_model(reach=[3, 99, 1, 5])  # in blocks of 2 prefix lengths: (2, 3), then (4, 5) for rows 1 and 3 only
    blocked = S.translation_reward(wm, stub_feats(4, 5), GOAL_IDS, block=2)
    assert wm.translator.calls == [(4, 2), (2, 2)]  # rows 0 and 2 said the goal in the first block: no second
    assert blocked[0].tolist() == reward.tolist() + [[0, 0, 0, 0, 1]]
    assert blocked[1].tolist() == cont.tolist() + [[1, 1, 1, 1, 0]]


def test_naive_reward_on_a_stub_translator():
    wm = stub_model(reach=[3, 99, 5])
    reward, cont = S.naive_reward(wm, stub_feats(3, 5), GOAL_IDS)
    assert wm.translator.calls == [(3,)]
    assert reward.tolist() == [[0, 0, 0, 0, 1], [0, 0, 0, 0, 0], [0, 0, 0, 0, 1]]
    assert (cont == 1).all()


def test_extrinsic_reward_head_learns_the_true_goal_test():
    torch.manual_seed(0)
    env = envs.make_env("babyai")
    wm, cfg = tiny_world_model()
    wm.eval()
    replay = S.Replay()
    for ep in S.explore(env, 300, np.random.default_rng(0), rewarded=False):
        replay.add_episode(ep)
    obs, info = env.reset()  # a scripted visit to the purple box, so the goal holds on some steps
    ep = S.start_episode(obs, info, rewarded=False)
    for action in [0, 0, 2, 2, 1, 1, 0, 1, 0]:
        obs, reward, terminated, _, info = env.step(action)
        S.record_step(ep, obs, action, reward, terminated, info)
    for _ in range(20):
        replay.add_episode(S.finish_episode(ep))
    torch.manual_seed(1)
    head, rate = S.train_extrinsic_reward(wm, replay.flat, [("purple", "box")], cfg, np.random.default_rng(0),
                                          updates=1500, batch=256)
    labels = envs.babyai_goal_reached(replay.flat["narrator_state"], [("purple", "box")])
    assert rate == pytest.approx(labels.mean())
    torch.manual_seed(1)  # the same posterior samples as in training: an untrained model's z is noise
    predicted = head.predict(S.posterior_features(wm, replay.flat))
    assert predicted[labels].mean() > 0.5 > predicted[~labels].mean()


def test_return_scale_statistics_move():
    scale = S.ReturnScale()
    for _ in range(1000):  # EMA rate 0.01: after 1000 updates the start value 0 has faded to 4e-5
        s = scale.update(torch.linspace(0, 10, 100))
    assert scale.low == pytest.approx(0.5, abs=0.05) and scale.high == pytest.approx(9.5, abs=0.1)
    assert s == pytest.approx(9.0, abs=0.15)
    assert S.ReturnScale().update(torch.zeros(10)) == 1.0  # never divides by less than 1


@pytest.mark.parametrize("goal", ["go to the blue dragon", "fetch the blue ball", "go to the grey ball", "", "  ", "?"])
def test_goal_the_narrator_cannot_say_is_refused_at_once(tmp_path, goal):
    result = run_main("--goal", goal, "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "go to the blue ball" in result.stderr  # it lists the goals this layout offers
    assert len(result.stderr.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "run")


@pytest.mark.parametrize("clauses,chancy", [([(2, 4)], False), ([(1, 2), (3, 5)], False), ([(3, 5), (1, 2)], False),
                                            ([(1, 2), (3, 5)], True)])
def test_reward_decoding_with_a_goal_gives_the_same_first_hits(clauses, chancy):
    torch.manual_seed(0)
    wm, cfg = tiny_world_model()
    wm.eval()
    if chancy:  # sentences of many lengths: finished rows leave the batch before the goal is said
        wm.translator.head = ChancyEnd(wm.translator.head)
    feats = torch.randn(8, 7, wm.translator.embed_latent.in_features)
    lengths = torch.arange(2, 8).expand(8, 6)
    full = wm.translator.greedy(feats, lengths)  # (8, 6, n)
    said = full[0, 3] if not chancy else full.flatten(0, 1)[(full != PAD).sum(-1).flatten().argmax()]  # the longest
    vocab_goal = [said[a:b] for a, b in clauses]  # whatever words the untrained translator says: a stand-in goal
    hits_full = S.entails(full.flatten(0, 1), vocab_goal).view(8, 6)
    short = wm.translator.greedy(feats, lengths, goal=vocab_goal)
    hits_short = S.entails(short.flatten(0, 1), vocab_goal).view(8, 6)
    first = lambda hits: S.first_hit_reward(F.pad(hits, (1, 0)))
    assert hits_full.any()
    for a, b in zip(first(hits_full), first(hits_short)):
        assert torch.equal(a, b)
    assert short.shape[-1] <= full.shape[-1]
    for r in torch.nonzero(hits_full.any(1)).flatten().tolist():  # the early stop: words the reward never reads
        p = int(hits_full[r].float().argmax())  # the plan's first prefix that entails the goal
        k = next(k for k in range(1, full.shape[-1] + 1) if S.entails(full[r, p, None, :k], vocab_goal))
        assert torch.equal(short[r, p, :k], full[r, p, :k])  # the words up to the goal's last ...
        assert (short[r, p:, k:] == PAD).all()  # ... and none after, nor after that step in its longer prefixes
    hits = S.translation_reward(wm, feats, vocab_goal, block=2)  # plans leave the batch at their first hit
    for a, b in zip(first(hits_full), hits):
        assert torch.equal(a, b)


# --- stochastic teleporter environment and narrator --------------------------------------------------------

TELEPORT_APPROACH = {"blue": ((1, 7), 0), "green": ((1, 4), 0), "left purple": ((5, 6), 2),
                     "right purple": ((5, 7), 0)}  # a cell beside each teleporter and the direction facing it


def teleport_from(env, name, seed):
    """Reset, stand beside teleporter ``name`` facing it, step forward: the narrator states of both steps."""
    _, info = env.reset(seed=seed)
    u = env.env.unwrapped
    u.agent_pos, u.agent_dir = TELEPORT_APPROACH[name]
    first = env._state()
    _, _, _, _, info = env.step(2)
    return np.stack([first, info["narrator_state"]])


def test_teleporter_passes_the_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env
    check_env(envs.make_env("teleport"), skip_render_check=True)


def test_teleporter_probabilities_match_the_table():
    env = envs.make_env("teleport")
    for i, (name, (_, _, targets)) in enumerate(envs.TELEPORTERS.items()):
        counts = np.zeros(len(targets))
        for seed in range(600):
            states = teleport_from(env, name, seed)
            assert states[1, 3] == i
            counts[states[1, 4]] += 1
            assert tuple(states[1, :2]) == targets[states[1, 4]][0]  # landed where it says
        assert np.allclose(counts / counts.sum(), [p for _, p in targets], atol=0.06), (name, counts)


def test_teleporter_is_seeded_by_its_own_rng():
    draws = [[teleport_from(envs.make_env("teleport"), "blue", seed)[1, 4] for seed in range(20)] for _ in range(2)]
    assert draws[0] == draws[1] and len(set(draws[0])) > 1


def test_teleport_narrator_names_every_landing_and_reads_back():
    env = envs.make_env("teleport")
    for name, (_, _, targets) in envs.TELEPORTERS.items():
        for seed in range(30):
            states = teleport_from(env, name, seed)
            region = narrators.REGION_OF[targets[states[1, 4]][0]]
            sentence = narrators.narrate_teleport(states)
            assert f"take the {name} teleporter to the {region}" in sentence
            assert narrators.read_teleports(sentence) == [(name, region)]
            assert set(sentence.split()) <= set(narrators.TELEPORT_VOCAB.words)


def test_teleport_narrator_goal_and_direction():
    env = envs.make_env("teleport")
    env.reset(seed=0)
    u = env.env.unwrapped
    u.agent_pos, u.agent_dir = (8, 3), 3  # two cells below the goal, facing it
    states = [env._state()]
    for _ in range(2):
        _, reward, terminated, _, info = env.step(2)
        states.append(info["narrator_state"])
    assert terminated and reward == pytest.approx(1 - 0.9 * 2 / 100)
    assert narrators.narrate_teleport(states) == "i start in the right corridor and reach the goal"
    assert narrators.narrate_teleport(states[:2]).endswith("and move towards the goal")
    assert narrators.narrate_teleport(states[1::-1]).endswith("and move away from the goal")
    assert narrators.narrate_teleport(states[:1]) == "i start in the right corridor and stay as far from the goal"


def test_reading_teleports_back_from_sentences():
    read = narrators.read_teleports
    assert read("i start in the blue room then take the blue teleporter to the purple room then take the right "
                "purple teleporter to the right corridor and move towards the goal") == [
        ("blue", "purple room"), ("right purple", "right corridor")]
    assert read("i start in the blue room and stay as far from the goal") == []
    for garbled in ("i start in the blue room then take the blue teleporter to the and reach the goal",
                    "i start in the blue room then take the blue teleporter to the blue room the goal",
                    "take the green teleporter to the purple room"):
        assert read(garbled) is None


def pooled_tvd(readings):
    """Per teleporter, the TVD of the landing frequencies of all ``readings`` pooled."""
    return S.tvd_of_frequencies(S.landing_frequencies(readings))


def teleport_tvd(sentences):
    """The evaluation's TVD of one episode's plans: for one episode, the authors' aggregation pools its plans."""
    return S.episode_averaged_tvd([[narrators.read_teleports(s) for s in sentences]])


def test_teleport_tvd_on_a_hand_example():
    blue = "i start in the blue room then take the blue teleporter to the {} and move towards the goal"
    sentences = [blue.format("green room")] * 3 + [blue.format("middle corridor")] * 1 + ["garbled words"]
    # blue: 3 x green room, 1 x middle corridor, 0 x purple room, 1 unreadable, of 5 outcomes
    expected = 0.5 * (abs(3 / 5 - 1 / 3) + abs(1 / 5 - 1 / 3) + abs(0 - 1 / 3) + 1 / 5)
    assert teleport_tvd(sentences) == {"blue": pytest.approx(expected)}
    exact = [blue.format(r) for r in ("green room", "middle corridor", "purple room")]
    assert teleport_tvd(exact) == {"blue": pytest.approx(0.0)}
    wrong = ["i start in the green room then take the green teleporter to the blue room and reach the goal"]
    assert teleport_tvd(wrong) == {"green": pytest.approx(1.0)}  # a destination it never leads to
    assert teleport_tvd(["i start in the blue room and stay as far from the goal"]) == {}


def test_episode_averaged_tvd_averages_each_episodes_landing_frequencies_as_the_paper_authors():
    blue = "i start in the blue room then take the blue teleporter to the {} and move towards the goal"
    green = "i start in the green room then take the green teleporter to the {} and move towards the goal"
    read = lambda sentences: [narrators.read_teleports(s) for s in sentences]  # noqa: E731
    first = read([blue.format("green room")] * 3 + [green.format("purple room")])
    second = read([blue.format("middle corridor")] + ["garbled words"])  # green unused here
    # blue: episode 1 all green room; episode 2 half middle corridor, half unreadable -> averaged (1/2, 1/4, 0, 1/4)
    blue_tvd = 0.5 * (abs(1 / 2 - 1 / 3) + abs(1 / 4 - 1 / 3) + abs(0 - 1 / 3) + 1 / 4)
    green_tvd = 0.5 * (abs(1 - 1 / 2) + 1 / 2)  # only episode 1 used it: all purple room vs 1/2, 1/2
    assert S.episode_averaged_tvd([first, second]) == {"blue": pytest.approx(blue_tvd),
                                                        "green": pytest.approx(green_tvd)}
    pooled = pooled_tvd(first + second)["blue"]  # 3 green room, 1 corridor, 1 unreadable of 5 per teleporter
    assert pooled == pytest.approx(0.5 * (abs(3 / 5 - 1 / 3) + abs(1 / 5 - 1 / 3) + 1 / 3 + 1 / 5))
    assert S.episode_averaged_tvd([first]) == pooled_tvd(first)  # one episode: the pooled TVD


def test_tvd_summary_leads_with_the_episode_averaged_tvd():
    final = {"tvd": 0.12, "floor": 0.03, "return": 0.87}  # evaluate_tvd's figures the summary reads
    assert S.tvd_summary(final) == ("final TVD 0.120 (episodes averaged, as the paper's authors; a perfect model with "
                                    "as many plans: 0.030), evaluation return 0.87")
    assert S.tvd_summary({"tvd": None, "floor": None, "return": 0.5}) == (
        "final TVD: none (no plan used a teleporter), evaluation return 0.50")


def test_actor_critic_ignores_everything_after_a_terminal_state():
    import copy
    torch.manual_seed(0)
    ac = S.ActorCritic(12, 3, tiny_config())
    feats = torch.randn(4, 6, 12)  # B=4, H=5
    reward, cont = S.first_hit_reward(torch.tensor([[0, 0, 1, 0, 0, 0]] * 4, dtype=torch.bool))
    actions = torch.randint(0, 3, (4, 5))
    other = actions.clone()
    other[:, 2:] = (other[:, 2:] + 1) % 3  # different actions from the terminal state s_2 on
    changed = actions.clone()
    changed[:, 1] = (changed[:, 1] + 1) % 3  # the action that reaches the goal state does matter
    loss = {name: copy.deepcopy(ac).update(feats, a, reward, cont)["actor_loss"]  # each from the same start
            for name, a in (("same", actions), ("after", other), ("before", changed))}
    assert loss["after"] == pytest.approx(loss["same"], abs=1e-7)
    assert loss["before"] != pytest.approx(loss["same"], abs=1e-7)


def test_actor_critic_update_makes_rewarded_actions_likelier_and_raises_the_critic_towards_the_return():
    torch.manual_seed(0)
    ac = S.ActorCritic(12, 3, tiny_config("--actor-lr", "1e-2", "--critic-lr", "1e-2"))
    feats, actions = torch.randn(8, 6, 12), torch.randint(0, 3, (8, 5))
    reward, cont = torch.ones(8, 6), torch.ones(8, 6)  # every step rewarded: each return above the critic's 0

    def taken():
        return ac.actor.log_probs(feats[:, :-1]).gather(-1, actions.unsqueeze(-1)).mean().item()

    before = taken()
    assert torch.allclose(ac.critic.predict(feats), torch.zeros(8, 6), atol=1e-6)
    ac.update(feats, actions, reward, cont)
    assert taken() > before + 1e-3  # positive advantages: the actions taken became likelier
    assert ac.critic.predict(feats).mean() > 0.002  # the critic moved up from 0, towards returns of ~5


def test_plan_evaluation_stops_where_the_model_or_the_episode_ends():
    wm, cfg = tiny_world_model("babyai", "--horizon", "15")
    wm.eval()
    env = envs.make_env("babyai")
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    whole_plan = lambda wm, feats: torch.tensor([feats.shape[1]])  # noqa: E731  the model never predicts an end
    full, records = S.evaluate_plans(env, wm, actor, narrate_babyai, 15, whole_plan, seed=0)
    assert len(records) == 1 and len(records[0]["is_first"]) == 1 + sum(p["steps"] for p in full)
    assert [p["steps"] for p in full] == [15, 15, 15, 15, 4]  # the env's 64-step limit ends the last one
    for p in full:  # each plan's translation scored against the narration of its own execution
        assert p["bleu4"] == pytest.approx(S.sentence_bleu4(p["plan"], p["narration"]))
        assert p["narration"] == narrate_babyai(records[0]["narrator_state"][p["start"]:p["start"] + p["steps"] + 1])
    greedy, read = wm.translator.greedy, []
    wm.translator.greedy = lambda feats, lengths, **kw: read.append(lengths.tolist()) or greedy(feats, lengths, **kw)
    predicted, _ = S.evaluate_plans(env, wm, actor, narrate_babyai, 15, lambda wm, feats: torch.tensor([7]), seed=0)
    assert [p["steps"] for p in predicted] == [6]  # the model predicts the end after 6 steps (7 latent states)
    assert read == [[7]]  # ... and the translation reads those 7 only
    last, _ = S.evaluate_plans(env, wm, actor, narrate_babyai, 15, lambda wm, feats: torch.tensor([15]), seed=0)
    assert [p["steps"] for p in last] == [14]  # an end predicted at the plan's last step but one still ends it
    steps = iter(range(1, 100))
    real, _ = S.evaluate_plans(env, wm, actor, narrate_babyai, 15, whole_plan, seed=0,
                               real_end=lambda episode: next(steps) == 20)
    assert [p["steps"] for p in real] == [15, 5]  # the real episode ends at its 20th step


def test_a_plan_said_twice_from_one_state_is_the_same_plan_and_sentence():
    # the deterministic evaluation imagines the prior's mode with the greedy actor: no draw may change the plan
    wm, cfg = tiny_world_model("babyai", "--horizon", "15")
    wm.eval()
    actor = S.Actor(wm.feat_size, wm.actions, cfg.hidden)
    belief = S.PosteriorFilter(wm, torch.Generator().manual_seed(0))
    belief.reset(envs.make_env("babyai").reset(seed=0)[0])
    whole_plan = lambda wm, feats: torch.tensor([feats.shape[1]])  # noqa: E731
    said = []
    for seed in range(3):
        torch.manual_seed(seed)  # whatever torch's global generator holds
        said.append(S.say_plan(wm, actor, belief, 15, whole_plan))
    assert said[0] == said[1] == said[2] and len(said[0][0]) == 15
    sampled = [wm.rssm.imagine(belief.h, belief.z, 15, actor.greedy, torch.Generator().manual_seed(k))[0]
               for k in range(2)]
    assert not torch.equal(*sampled)  # where the prior is sampled, two dreams from one state differ


def test_plan_evaluation_of_one_seed_draws_the_same_teleports():
    # a reused run redoes its report (plans.png, report.json's plan BLEU-4) on a fresh env: the teleports its plans
    # meet must follow the evaluation's seed, not the entropy a fresh env's RNG starts from
    wm, cfg = tiny_world_model("teleport", "--horizon", "3")
    wm.eval()

    class Scripted:  # forward, left, forward: from the start onto the blue teleporter (three landings)
        def __init__(self):
            self.actions = iter([2, 0, 2] * 99)

        def greedy(self, feat):
            return torch.full(feat.shape[:1], next(self.actions))

    def landings(seed):
        _, records = S.evaluate_plans(envs.make_env("teleport"), wm, Scripted(), narrators.narrate_teleport, 3,
                                      lambda wm, feats: torch.tensor([feats.shape[1]]), seed=seed,
                                      real_end=lambda episode: episode["narrator_state"][-1][3] >= 0)
        used = records[0]["narrator_state"][-1]  # (5,): x, y, direction, teleporter, destination
        assert used[3] == 0  # the blue one
        return int(used[4])

    first = [landings(seed) for seed in range(8)]
    assert [landings(seed) for seed in range(8)] == first  # a third of a chance each that it held unseeded
    assert len(set(first)) > 1  # ... and the seed decides


def test_the_constant_sentence_is_the_bleu_best_narration_not_the_most_frequent():
    narrations = ["i will stay in place"] * 3 + [
        "i will walk east and collect wood", "i will walk east and collect wood twice",
        "i will walk east and collect stone", "i will walk east and collect wood then place a table"]
    mean_bleu = {c: np.mean([S.sentence_bleu4(c, n) for n in narrations]) for c in narrations}
    assert max(set(narrations), key=narrations.count) == "i will stay in place"  # most frequent: 3 of 7 ...
    assert S.constant_sentence(narrations) == "i will walk east and collect wood"  # ... the brevity penalty
    assert mean_bleu["i will walk east and collect wood"] == max(mean_bleu.values())  # keeps it from scoring best


def test_predicted_plan_ends_from_the_continue_head_and_from_the_goal():
    wm = types.SimpleNamespace(continues=lambda feats: feats[..., 0])  # "not terminal" probability = feature 0
    feats = torch.ones(2, 5, 1)
    feats[0, 3, 0] = 0.0  # plan 0: s_3 is terminal
    assert S.plan_lengths_from_continue(wm, feats).tolist() == [4, 5]  # s_0..s_3, and the whole plan
    stub = stub_model(reach=[3, 99])
    assert S.plan_lengths_from_goal(stub, stub_feats(2, 5), GOAL_IDS).tolist() == [3, 5]


TINY_TELEPORT = ["--env", "teleport", "--env-steps", "600", "--prefill", "200", "--train-every", "8",
                 "--eval-steps", "300", "--eval-episodes", "2", "--tvd-plans", "4", "--log-every", "10",
                 "--max-tokens", "40", "--checkpoint-every", "2"]


@pytest.fixture(scope="module")
def teleport_run(tmp_path_factory):
    """One tiny online teleporter run, which several tests read (each run costs seconds)."""
    root = tmp_path_factory.mktemp("teleport")
    result = run_cli(*TINY, *TINY_TELEPORT, "--run-dir", str(root / "tp"), cwd=root)
    assert result.returncode == 0, result.stderr
    return str(root / "tp"), result


def test_teleport_smoke_run_trains_online_evaluates_and_refuses_other_checkpoints(tmp_path, teleport_run):
    run_dir, first = teleport_run
    last = first.stdout.strip().splitlines()[-1]
    assert last.startswith("final TVD") and "evaluation return" in last
    for name in ("somniloquy.pt", "metrics.jsonl", "tvd.png", "report.json"):
        assert os.path.exists(os.path.join(run_dir, name))
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    evals = [r for r in rows if "tvd" in r]
    train = [r for r in rows if "loss/trans" in r]
    assert [r["env_steps"] for r in evals] == [300, 600]
    assert [r["updates"] for r in train] == [10, 20, 30, 40, 50]  # (600 - 200) / 8 updates, one line per 10
    assert all(0 <= r["return"] <= 1 for r in evals)
    tvd_keys = {"tvd", "per_teleporter", "floor", "unreadable", "return", "success", "examples"}
    assert all(set(r) == {"env_steps", "updates", "time_s", *tvd_keys} for r in evals)  # evaluate_tvd's, no more
    assert all(len(r["examples"]) <= 5 and all(isinstance(e, str) for e in r["examples"]) for r in evals)
    assert all((r["tvd"] is None) == (r["floor"] is None) and 0 <= r["unreadable"] <= 1 for r in evals)  # None: unused
    assert not os.path.exists(os.path.join(run_dir, "replay.npz"))  # an online run keeps its replay in resume.pt only
    final = torch.load(os.path.join(run_dir, "somniloquy.pt"), weights_only=False)  # saved_model's one format
    assert set(final) == {"settings", "state_dict", "vocab", "actor", "critic", "history", "timing"}
    assert set(final["settings"]) == set(S.ONLINE_KEYS) and final["history"] == evals
    assert tvd_keys <= set(json.load(open(os.path.join(run_dir, "report.json"))))
    again = run_main(*TINY, *TINY_TELEPORT, "--run-dir", run_dir, cwd=tmp_path)
    assert again.returncode == 0 and "reusing the trained run" in again.stdout, again.stderr
    babyai = run_main(*TINY, "--run-dir", str(tmp_path / "bb"), cwd=tmp_path)
    assert babyai.returncode == 0, babyai.stderr
    for args in (["--env", "teleport", "--world-model", str(tmp_path / "bb" / "world_model.pt")],
                 ["--world-model", os.path.join(run_dir, "somniloquy.pt"), "--goal", "go to the blue ball"]):
        refused = run_main(*TINY, *args, cwd=tmp_path)
        assert refused.returncode == 2 and "--env" in refused.stderr and "Traceback" not in refused.stderr


def test_teleporter_terminates_only_at_the_goal_and_the_replay_says_so():
    env = envs.make_env("teleport")
    env.reset(seed=0)
    u = env.env.unwrapped
    u.agent_pos, u.agent_dir = (7, 1), 0  # beside the goal, facing it
    obs, reward, terminated, truncated, info = env.step(2)
    assert terminated and not truncated and reward > 0.5
    episodes = S.explore(env, 1200, np.random.default_rng(0), rewarded=True)
    for ep in episodes:
        assert (ep["is_terminal"] == (ep["reward"] > 0)).all()  # a terminal step is exactly a goal step
        if len(ep["is_first"]) == env.max_steps + 1:  # a time-out is not a terminal
            assert not ep["is_terminal"].any()


def test_perfect_readings_have_a_small_tvd_that_shrinks_with_more_plans():
    rng = np.random.default_rng(0)
    few = [pooled_tvd(S.perfect_readings([[("blue", "x")]] * 30, rng))["blue"] for _ in range(200)]
    many = pooled_tvd(S.perfect_readings([[("blue", "x")]] * 3000, rng))["blue"]
    assert 0.05 < np.mean(few) < 0.15 and many < 0.03  # 30 plans leave a floor of about 0.1 for 1/3-1/3-1/3
    assert S.perfect_readings([None, [("green", "x")]], rng)[0][0][0] == "green"  # unreadable ones dropped


def test_continue_target_is_one_minus_is_terminal_and_reward_terms_follow_the_batch():
    torch.manual_seed(0)
    wm, cfg = tiny_world_model("teleport", "--max-tokens", "40")
    env = envs.make_env("teleport")
    replay = S.Replay()
    for ep in S.explore(env, 200, np.random.default_rng(0), rewarded=True):
        replay.add_episode(ep)
    chunk = replay.sample(2, 16, np.random.default_rng(0))
    chunk["is_terminal"] = np.zeros_like(chunk["is_terminal"])
    chunk["is_terminal"][0, 5] = chunk["is_terminal"][1, 9] = True  # a mix, so a swapped target shows
    windows = S.cut_windows(chunk["is_first"], cfg.window, np.random.default_rng(0))
    tokens = torch.as_tensor(S.narrate_windows(narrators.narrate_teleport, wm.vocab, chunk["narrator_state"],
                                               windows, cfg.max_tokens))
    batch = S.to_torch(chunk, wm.encoder.keys, "cpu")
    _, metrics, feat = S.world_model_loss(wm, batch, windows, tokens)
    logits = wm.cont(feat).squeeze(-1)
    terminal = batch["is_terminal"].float()
    expected = F.binary_cross_entropy_with_logits(logits, 1.0 - terminal)
    assert metrics["loss/cont"].item() == pytest.approx(expected.item(), rel=1e-5)
    swapped = F.binary_cross_entropy_with_logits(logits, terminal)
    assert metrics["loss/cont"].item() != pytest.approx(swapped.item(), rel=1e-3)
    no_reward = {k: v for k, v in batch.items() if k not in ("reward", "is_terminal")}  # a reward-free replay
    _, metrics, _ = S.world_model_loss(wm, no_reward, windows, tokens)
    assert "loss/cont" not in metrics and "loss/reward" not in metrics


def test_online_actor_critic_starts_from_every_replayed_posterior_state():
    torch.manual_seed(0)
    wm, cfg = tiny_world_model("teleport")
    ac = S.ActorCritic(wm.feat_size, wm.actions, cfg)
    seen = {}
    ac.update = lambda feats, actions, reward, cont: seen.update(feats=feats, actions=actions, reward=reward,
                                                                 cont=cont) or {}
    with torch.no_grad():  # heads that say "reward 2" and "continue with probability sigmoid(3)" everywhere
        wm.reward.net[-1].weight.zero_(), wm.reward.net[-1].bias.copy_(torch.log(S.two_hot(torch.tensor(2.0)) + 1e-30))
        wm.cont[-1].weight.zero_(), wm.cont[-1].bias.fill_(3.0)
    feat = torch.randn(3, 5, wm.feat_size)  # (B, T, F) posterior feats of a replayed batch
    is_terminal = torch.zeros(3, 5, dtype=torch.bool)
    is_terminal[1, 2] = True
    S.actor_critic_from_replay(wm, ac, feat, is_terminal, horizon=4)
    assert seen["feats"].shape == (15, 5, wm.feat_size) and seen["actions"].shape == (15, 4)
    assert torch.equal(seen["feats"][:, 0], feat.flatten(0, 1))  # every one of the B*T states is a start
    assert seen["cont"][:, 0].tolist() == [0.0 if i == 7 else 1.0 for i in range(15)]  # a terminal start
    assert torch.allclose(seen["cont"][:, 1:], torch.sigmoid(torch.tensor(3.0)), atol=1e-3)  # the continue head
    assert torch.allclose(seen["reward"], torch.tensor(2.0), atol=1e-3)  # the learned reward head


def test_imagination_samples_the_prior_not_the_posterior():
    torch.manual_seed(0)
    rssm = S.RSSM(6, 3, deter=8, stoch=4, classes=5, hidden=8, unimix=0.0)
    for net, cls in ((rssm.prior_net, 0), (rssm.posterior_net, 1)):  # prior says class 0, posterior class 1
        torch.nn.init.zeros_(net[-1].weight)
        with torch.no_grad():
            net[-1].bias.copy_(torch.tensor([100.0 if k == cls else 0.0 for k in range(5)] * 4))
    h, z = rssm.initial(7, "cpu")
    feats, _ = rssm.imagine(h, z, 6, torch.randint(0, 3, (7, 6)))  # (7, 7, F): start + 6 imagined
    _, zs = rssm.split(feats[:, 1:])
    assert (zs.unflatten(-1, (4, 5)).argmax(-1) == 0).all()
    _, z_post, _ = rssm.observe_step(h, z, torch.zeros(7, 3), torch.randn(7, 6), torch.zeros(7, dtype=torch.bool))
    assert (z_post.unflatten(-1, (4, 5)).argmax(-1) == 1).all()  # the posterior really says something else


def test_latent_samples_are_one_hot_with_straight_through_gradients_and_the_same_without():
    logits = torch.randn(6, 4, 5, requires_grad=True)
    torch.manual_seed(0)
    z = S.RSSM.sample(logits)  # (6, 20)
    (z * torch.arange(20.0)).sum().backward()
    probs = logits.detach().clone().requires_grad_()
    (probs.softmax(-1).flatten(-2) * torch.arange(20.0)).sum().backward()
    assert logits.grad.abs().sum() > 0  # the gradient of the probabilities passes straight through, unchanged
    assert torch.allclose(logits.grad, probs.grad, atol=1e-6)
    torch.manual_seed(0)
    with torch.no_grad():
        plain = S.RSSM.sample(logits)
    assert torch.equal(plain, z.detach().round()) and (plain.unflatten(-1, (4, 5)).sum(-1) == 1).all()


def test_one_percent_unimix_in_prior_posterior_and_actor():
    rssm = S.RSSM(6, 3, deter=8, stoch=4, classes=5, hidden=8)  # unimix 0.01 by default
    logits = rssm.log_probs(torch.tensor([[50.0, 0, 0, 0, 0] * 4]))  # a near one-hot raw distribution
    assert logits.shape == (1, 4, 5) and torch.allclose(logits.exp().min(), torch.tensor(0.01 / 5), rtol=1e-4)
    assert torch.allclose(logits.exp().sum(-1), torch.ones(1, 4))
    mixture = S.MixturePriorRSSM(6, 3, deter=8, stoch=4, classes=5, hidden=8, components=2)
    with torch.no_grad():
        mixture.prior_net[-1].weight.mul_(100), mixture.prior_net[-1].bias[:2].copy_(torch.tensor([60.0, 0.0]))
    weights, groups = mixture.prior(torch.randn(9, 8))  # (9, 2), (9, 2, 4, 5): the weights are mixed as a group is
    assert (weights.exp() >= 0.01 / 2 - 1e-6).all() and torch.allclose(weights.exp().sum(-1), torch.ones(9))
    for probs in (rssm.prior(torch.randn(9, 8)).exp(), groups.exp(),
                  rssm.observe_step(torch.zeros(9, 8), torch.zeros(9, 20), torch.zeros(9, 3), torch.randn(9, 6),
                                    torch.zeros(9, dtype=torch.bool))[2].exp()):
        assert (probs >= 0.01 / 5 - 1e-6).all()
    torch.manual_seed(0)
    draws = S.RSSM.sample(logits.expand(20000, 4, 5))  # (20000, 20)
    off = 1 - draws.unflatten(-1, (4, 5))[..., 0].mean()
    assert off.item() == pytest.approx(0.01 * 4 / 5, abs=0.002)  # 0.8% of draws leave the mode
    actor = S.Actor(8, 3, 16)
    torch.nn.init.zeros_(actor.net[-1].weight)
    with torch.no_grad():
        actor.net[-1].bias.copy_(torch.tensor([60.0, 0.0, 0.0]))
    assert torch.allclose(actor.log_probs(torch.randn(2, 8)).exp()[:, 1:], torch.tensor(0.01 / 3), rtol=1e-4)


# --- the online loop: its own evaluation env and generators, seeded, resumable -----------------------------

def metric_rows(path, drop=("time_s",)):
    """The metric lines of a run, without the wall-clock fields that differ between any two runs."""
    return [{k: v for k, v in json.loads(line).items() if k not in drop} for line in open(path)]


def act(run):
    """One env step of train()'s online loop (Algorithm 1 lines 3-7), as train() takes it."""
    with torch.no_grad():
        action = int(run.ac.actor.sample(run.belief.feat))
    reward, done, _ = S.env_step(run.env, run.belief, action, run.episode)
    run.step, run.episode_return = run.step + 1, run.episode_return + reward
    if done:
        run.end_episode()


def update(run):
    """One update of train()'s online loop: world model + translator (lines 9-20), then the actor-critic."""
    run.updates += 1
    _, feat, is_terminal = S.train_step(run.wm, run.opt, run.replay, run.spec.narrate, run.cfg, run.rng)
    S.actor_critic_from_replay(run.wm, run.ac, feat, is_terminal, run.cfg.horizon)


def test_two_tiny_runs_with_one_seed_write_identical_metrics(tmp_path, teleport_run):
    babyai = [*TINY, *TINY_POLICY, "--goal", "go to the blue ball"]
    for run, launch in (("a", run_cli), ("b", run_main)):  # two processes: nothing may depend on memory addresses
        result = launch(*babyai, "--run-dir", str(tmp_path / run), cwd=tmp_path)
        assert result.returncode == 0, result.stderr
    for f in ("wm_metrics.jsonl", "policy-go_to_the_blue_ball-translation/policy_metrics.jsonl"):
        a, b = metric_rows(tmp_path / "a" / f), metric_rows(tmp_path / "b" / f)
        assert a == b and len(a) >= 2, f
    again = run_main(*TINY, *TINY_TELEPORT, "--run-dir", str(tmp_path / "tp"), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    a, b = (metric_rows(os.path.join(d, "metrics.jsonl")) for d in (teleport_run[0], tmp_path / "tp"))
    assert a == b and len(a) == 7  # 5 training lines, 2 evaluations: the teleports are seeded too


def test_evaluation_settings_leave_the_training_run_untouched(tmp_path, teleport_run):
    result = run_main(*TINY, *TINY_TELEPORT, "--tvd-plans", "7", "--eval-steps", "200", "--eval-episodes", "1",
                      "--run-dir", str(tmp_path / "tp"), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    a, b = ([r for r in metric_rows(os.path.join(d, "metrics.jsonl")) if "loss/trans" in r]
            for d in (teleport_run[0], tmp_path / "tp"))
    assert a == b and len(a) == 5


def test_an_env_step_records_the_transition_and_filters_the_new_observation():
    env, seen = envs.make_env("teleport"), []
    belief = types.SimpleNamespace(step=lambda obs, action: seen.append((obs, action)))  # records what it filters
    obs, info = env.reset(seed=0)
    episode = S.start_episode(obs, info, rewarded=True)
    reward, done, info = S.env_step(env, belief, 2, episode)
    assert not done and len(seen) == 1 and seen[0][1] == 2 and np.array_equal(seen[0][0]["image"], episode["image"][-1])
    assert (episode["action"], episode["is_first"], episode["reward"]) == ([0, 2], [True, False], [0.0, reward])
    assert np.array_equal(episode["narrator_state"][-1], info["narrator_state"])
    S.env_step(env, belief, 0)  # no episode: filtered, not recorded
    assert len(seen) == 2 and len(episode["action"]) == 2
    u = env.env.unwrapped
    u.agent_pos, u.agent_dir = (7, 1), 0  # beside the goal, facing it
    reward, done, _ = S.env_step(env, belief, 2, episode)
    assert done and reward > 0.5 and episode["is_terminal"] == [False, False, True]
    env.reset(seed=0)
    steps = 1 + next(t for t in range(999) if S.env_step(env, belief, 0)[1])  # turning in place: the time limit
    assert steps == env.max_steps


def test_evaluation_plays_its_own_env_and_leaves_the_training_episode_alone(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config(*TINY_TELEPORT)
    run = S.Run(cfg, S.ENVS["teleport"], str(tmp_path))
    assert run.eval_env is not run.env
    for _ in range(5):
        act(run)
    u = run.env.env.unwrapped
    before = (tuple(u.agent_pos), u.agent_dir, u.step_count, len(run.episode["is_first"]), len(run.replay))
    run.evaluate()
    assert (tuple(u.agent_pos), u.agent_dir, u.step_count, len(run.episode["is_first"]), len(run.replay)) == before
    prefilled = int(run.replay.flat["is_first"].sum())
    for _ in range(300):  # every stored transition is one the environment can make: a turn, a move, a teleport
        act(run)
    assert len(run.returns) >= 2 and int(run.replay.flat["is_first"].sum()) == prefilled + len(run.returns)
    last = np.flatnonzero(run.replay.flat["is_first"])[-1]  # the last episode that ended, its return recorded
    assert run.returns[-1] == pytest.approx(float(run.replay.flat["reward"][last:].sum()))
    assert run.episode["is_first"] == [True] + [False] * (len(run.episode["is_first"]) - 1)  # a new one going on
    for ep in [run.replay.flat, S.finish_episode(run.episode)]:
        states, first = ep["narrator_state"], ep["is_first"]
        for prev, cur, new in zip(states[:-1], states[1:], first[1:]):
            if not new and cur[3] < 0:
                moved = abs(cur[0] - prev[0]) + abs(cur[1] - prev[1])
                assert moved <= 1 and (moved == 0 or cur[2] == prev[2]), (prev, cur)


def run_until_checkpoint_then_kill(args, run_dir, cwd):
    """Start a run, wait for its first checkpoint, stop it with SIGTERM (as a scheduler would): its stderr."""
    import signal
    import time
    proc = subprocess.Popen([sys.executable, os.path.abspath("somniloquy.py"), *args, "--run-dir", run_dir],
                            cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not os.path.exists(os.path.join(run_dir, "resume.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr  # it was stopped part-way, not finished
    assert "resume.pt" in stderr and "Traceback" not in stderr
    return stderr


def test_killed_runs_go_on_from_their_last_checkpoint(tmp_path, teleport_run):
    babyai = [*TINY, "--updates", "80", "--checkpoint-every", "5", "--log-every", "5"]  # seconds left to stop it
    assert run_main(*babyai, "--run-dir", str(tmp_path / "bb-whole"), cwd=tmp_path).returncode == 0
    for name, args, whole, metrics in (("bb", babyai, str(tmp_path / "bb-whole"), "wm_metrics.jsonl"),
                                       ("tp", [*TINY, *TINY_TELEPORT], teleport_run[0], "metrics.jsonl")):
        killed = str(tmp_path / f"{name}-killed")
        run_until_checkpoint_then_kill(args, killed, tmp_path)
        again = run_main(*args, "--run-dir", killed, cwd=tmp_path)
        assert again.returncode == 0 and "going on from" in again.stdout, again.stderr
        assert not os.path.exists(os.path.join(killed, "resume.pt"))  # a finished run leaves no resume state
        a, b = metric_rows(os.path.join(whole, metrics)), metric_rows(os.path.join(killed, metrics))
        counters = [{k: r[k] for k in ("env_steps", "updates")} for r in a]
        assert counters == [{k: r[k] for k in ("env_steps", "updates")} for r in b]
        if name == "bb":  # a fixed replay and every generator restored: the very same run
            assert a == b


def test_one_horizon_flag_with_a_default_per_environment():
    assert S.parse_config([]).horizon == 31 and S.parse_config(["--env", "teleport"]).horizon == 15
    assert S.parse_config(["--env", "teleport", "--horizon", "7"]).horizon == 7


REMOVED_FLAGS = ("--prior-autoregressive", "--free-bits-on", "--free-bits-dyn", "--relaxed-wta", "--relaxed-wta-steps",
                 "--nonsaturating-prior", "--keep-replay")


def test_the_help_lists_none_of_the_removed_research_options():
    result = run_main("--help", cwd=os.getcwd())
    assert result.returncode == 0 and "--prior-components" in result.stdout and "--free-bits" in result.stdout
    listed = set(re.findall(r"--[a-z][a-z0-9-]*", result.stdout))
    assert listed.isdisjoint(REMOVED_FLAGS + tuple("--no-" + f[2:] for f in REMOVED_FLAGS)), listed
    for flag in REMOVED_FLAGS:  # and none is accepted any more
        with pytest.raises(SystemExit):
            with contextlib.redirect_stderr(io.StringIO()):
                S.parse_config(["--env", "teleport", flag, "1"])


def test_the_teleporter_defaults_to_dreamerv3s_prior_and_the_mixture_is_asked_for():
    assert S.parse_config(["--env", "teleport"]).prior_components == 1
    wm, _ = tiny_world_model("teleport")
    assert type(wm.rssm) is S.RSSM
    wm, cfg = tiny_world_model("teleport", "--prior-components", "4")
    assert cfg.prior_components == 4 and type(wm.rssm) is S.MixturePriorRSSM and wm.rssm.C == 4
    assert wm.rssm.prior_net[-1].out_features == 4 + 4 * cfg.stoch * cfg.classes  # C weights, then C sets of groups


def test_imagination_with_given_actions_follows_them_in_order():
    torch.manual_seed(0)
    rssm = S.RSSM(6, 3, deter=8, stoch=4, classes=5, hidden=8)
    h, z = torch.randn(2, 8), S.RSSM.sample(torch.randn(2, 4, 5))
    actions = torch.tensor([[0, 2, 1, 1], [2, 2, 0, 1]])
    given, taken = rssm.imagine(h, z, 4, actions, torch.Generator().manual_seed(1))
    steps = iter(actions.T)
    policy, _ = rssm.imagine(h, z, 4, lambda feat: next(steps), torch.Generator().manual_seed(1))
    assert torch.equal(taken, actions) and torch.equal(given, policy) and given.shape == (2, 5, 8 + 20)
    assert torch.equal(given[:, 0], S.RSSM.feat(h, z))  # s_hat_0 is the start state itself


def test_a_checkpoint_restores_every_piece_of_an_online_run(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config(*TINY_TELEPORT)
    spec = S.ENVS["teleport"]
    run = S.Run(cfg, spec, str(tmp_path))
    for _ in range(3):
        for _ in range(cfg.train_every):
            act(run)
        update(run)
    run.checkpoint()
    state = S.read_checkpoint(str(tmp_path / "resume.pt"), "cpu")
    assert "state_dict" in state and set(state["settings"]) == set(S.ONLINE_KEYS)  # saved_model's format
    (tmp_path / "again").mkdir()
    again = S.Run(cfg, spec, str(tmp_path / "again"), state)
    for a, b in ((run.wm, again.wm), (run.ac, again.ac)):  # the slow critic is part of the actor-critic
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    for a, b in ((run.opt, again.opt), (run.ac.actor_opt, again.ac.actor_opt), (run.ac.critic_opt, again.ac.critic_opt)):
        assert str(a.state_dict()) == str(b.state_dict())
    assert (run.ac.scale.low, run.ac.scale.high) == (again.ac.scale.low, again.ac.scale.high) != (0.0, 0.0)
    assert (run.step, run.updates, run.returns) == (again.step, again.updates, again.returns)
    assert len(again.replay) == len(run.replay) + len(run.episode["is_first"])  # the episode in progress, cut
    assert run.rng.bit_generator.state == again.rng.bit_generator.state


def test_retrain_gives_up_an_interrupted_run_with_other_settings(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    torch.save({"settings": {"env": "babyai", "deter": 999}}, run_dir / "resume.pt")
    refused = run_main(*TINY, "--run-dir", str(run_dir), cwd=tmp_path)
    assert refused.returncode == 2 and "--deter 999" in refused.stderr and "Traceback" not in refused.stderr
    (run_dir / "world_model.pt").write_bytes(b"a finished model")
    cfg = tiny_config("--retrain", "--run-dir", str(run_dir))
    assert S.find_run(cfg, str(run_dir), "world_model.pt", S.WORLD_MODEL_KEYS) == ("fresh", None)
    assert not (run_dir / "resume.pt").exists()  # given up at once, not at the first checkpoint
    fresh = run_main(*TINY, "--retrain", "--run-dir", str(run_dir), cwd=tmp_path)
    assert fresh.returncode == 0 and "going on" not in fresh.stdout, fresh.stderr
    assert not (run_dir / "resume.pt").exists() and (run_dir / "world_model.pt").exists()


def test_a_resume_state_of_the_previous_format_is_refused_in_one_line(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = tiny_config("--run-dir", str(run_dir))
    settings = {k: getattr(cfg, k) for k in S.WORLD_MODEL_KEYS}  # the same settings: only the format differs
    torch.save({"settings": settings, "wm": {}}, run_dir / "resume.pt")  # the model under "wm", as before
    refused = run_main(*TINY, "--run-dir", str(run_dir), cwd=tmp_path)
    assert refused.returncode == 2 and "older version" in refused.stderr and "Traceback" not in refused.stderr


# --- Crafter -----------------------------------------------------------------------------------------------

def crafter_rollout(env, actions, seed=None):
    """Frames and narrator states of one action sequence from reset, a step each (a new episode where one ends)."""
    obs, info = env.reset(seed=seed)
    frames, states = [obs["image"]], [info["narrator_state"]]
    for a in actions:
        obs, _, terminated, truncated, info = env.step(int(a))
        frames.append(obs["image"]), states.append(info["narrator_state"])
        if terminated or truncated:
            env.reset()
    return np.array(frames), np.array(states)


CRAFTER_DIGEST = """
import hashlib, sys, numpy as np
sys.path.insert(0, {root!r})
import envs, test_somniloquy as T
frames, states = T.crafter_rollout(envs.Crafter(3), np.random.default_rng(7).integers(17, size=500))
print(hashlib.sha256(frames.tobytes() + states.tobytes()).hexdigest())
"""


def crafter_digest_in_a_new_process():
    code = CRAFTER_DIGEST.format(root=os.path.abspath("."))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout.strip()


def test_crafter_is_deterministic_within_and_across_processes():
    import hashlib
    actions = np.random.default_rng(7).integers(17, size=500)
    a, b = crafter_rollout(envs.Crafter(3), actions), crafter_rollout(envs.Crafter(3), actions)
    assert (a[0] == b[0]).all() and (a[1] == b[1]).all()
    assert len({tuple(s[envs.CRAFTER_STATE["position"]]) for s in a[1]}) > 20  # it did go places
    digest = hashlib.sha256(a[0].tobytes() + a[1].tobytes()).hexdigest()
    assert crafter_digest_in_a_new_process() == digest


def test_crafter_keeps_one_world_whatever_the_reset_seed():
    env = envs.Crafter(5)
    first, _ = env.reset(seed=1)
    for _ in range(30):
        env.step(3)
    again, _ = env.reset(seed=2)
    assert (first["image"] == again["image"]).all()
    other, _ = envs.Crafter(6).reset(seed=1)
    assert (first["image"] != other["image"]).any()


def test_crafter_episodes_draw_their_own_creature_moves_from_the_reset_seed():
    def creatures(env, seed=None):  # where every creature is after 40 steps of doing nothing
        env.reset(seed=seed)
        for _ in range(40):
            env.step(0)
        return sorted((type(o).__name__, tuple(o.pos)) for o in env._env._world.objects if o is not env._env._player)

    env = envs.Crafter(0)
    first = creatures(env, seed=5)
    assert creatures(env) != first  # the next episode in the same world: the creatures walk otherwise
    assert creatures(env, seed=5) == first == creatures(envs.Crafter(0), seed=5)  # the seed repeats them


def test_crafter_snapshot_reset_gives_the_rollout_of_a_real_reset():
    from gymnasium.utils import seeding
    actions = np.random.default_rng(2).integers(17, size=300)
    env = envs.Crafter(4)
    crafter_rollout(env, actions[:100])  # play a while, so the restored world is not just the untouched one
    frames, _ = crafter_rollout(env, actions, seed=9)  # a reset restored from the snapshot
    real = envs._OrderedCrafter(seed=4, length=envs.Crafter.max_steps)  # world generation itself
    expected = [real.reset()]
    real._world.random.seed(int(seeding.np_random(9)[0].integers(2 ** 31)))  # the reset's creature seed
    for a in actions:  # one episode: crafter's own next reset would generate another world
        frame, _, done, _ = real.step(int(a))
        expected.append(frame)
        if done:
            break
    assert len(expected) > 100 and (frames[:len(expected)] == np.array(expected)).all()


def test_crafter_passes_the_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env
    env = envs.Crafter(0)
    check_env(env, skip_render_check=True)
    obs, info = env.reset()
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8 and env.action_space.n == 17
    assert set(obs) == {"image"} and info["narrator_state"].shape == (106,)


def test_crafter_terminates_on_death_and_truncates_at_the_time_limit():
    env = envs.Crafter(0)
    env.max_steps = 1000
    env.reset()
    env._env._player.health = 0
    _, _, terminated, truncated, info = env.step(0)
    assert terminated and not truncated
    assert narrators.narrate_crafter(np.array([info["narrator_state"]] * 2)).endswith("and die")
    env.reset()
    env._env._length = 20
    flags = [env.step(0)[2:4] for _ in range(20)]
    assert flags[-1] == (False, True) and not any(t or u for t, u in flags[:-1])
    first, _ = env.reset()
    _, reward, _, _, _ = env.step(5)  # the reward of crafter itself: here health unchanged, nothing unlocked
    assert reward == 0.0


def crafter_state(**changes):
    """A narrator state on grass at (32, 32), facing south, full vitals, nothing collected; ``view`` maps
    (dx, dy) offsets from the player to semantic names, the other keys set inventory items or achievements."""
    s = np.zeros(106, np.int64)
    view = np.full(envs.CRAFTER_VIEW, envs.CRAFTER_IDS["grass"])
    view[4, 3] = envs.CRAFTER_IDS["player"]
    for (dx, dy), name in changes.pop("view", {}).items():
        view[4 + dx, 3 + dy] = envs.CRAFTER_IDS[name]
    s[envs.CRAFTER_STATE["view"]] = view.ravel()
    inventory = {k: 9 if k in ("health", "food", "drink", "energy") else 0 for k in envs.CRAFTER_ITEMS}
    achieved = dict.fromkeys(envs.CRAFTER_ACHIEVEMENTS, 0)
    for k, v in changes.items():
        (inventory if k in inventory else achieved)[k] = v
    s[envs.CRAFTER_STATE["inventory"]] = list(inventory.values())
    s[envs.CRAFTER_STATE["achievements"]] = list(achieved.values())
    s[envs.CRAFTER_STATE["facing"]] = (0, 1)
    s[envs.CRAFTER_STATE["position"]] = changes.get("position", (32, 32))
    return s


def at(state, x, y, sleeping=False):
    state = state.copy()
    state[envs.CRAFTER_STATE["position"]] = (x, y)
    state[envs.CRAFTER_STATE["sleeping"]] = sleeping
    return state


def test_crafter_narrator_on_scripted_trajectories():
    narrate = narrators.narrate_crafter
    wood = [crafter_state(), crafter_state(wood=1, collect_wood=1), crafter_state(wood=2, collect_wood=2)]
    table = wood + [crafter_state(collect_wood=2, place_table=1)]  # the wood is used up: both are still said
    pickaxe = [crafter_state(wood=1), crafter_state(wood_pickaxe=1, make_wood_pickaxe=1)]
    assert narrate(wood) == "i will stay in place and collect wood twice"
    assert narrate(table) == "i will stay in place and collect wood twice then place a table"
    assert narrate(pickaxe) == "i will stay in place and make a wood pickaxe"
    water = [crafter_state(drink=5), crafter_state(drink=6, collect_drink=1)]
    assert narrate([at(s, 32, 32 - i) for i, s in enumerate(water)]) == "i will walk north and drink water"
    cow = [crafter_state(), crafter_state(view={(1, 0): "cow"}), crafter_state(food=9, eat_cow=1)]
    assert narrate([at(s, 32 + i, 32 + i) for i, s in enumerate(cow)]) == \
        "i will walk south east and eat a cow"  # a cow wanders at random: coming next to one is not said
    sapling = [crafter_state(), crafter_state(sapling=1, collect_sapling=1)]  # found by chance: not said either
    assert narrate(sapling) == "i will stay in place"
    walk = lambda cells: [at(crafter_state(), x, y) for x, y in cells]  # noqa: E731
    sideways = walk([(32, 32), (33, 32), (34, 32), (34, 33), (35, 33), (36, 33)])  # 4 east, 1 south
    assert narrate(sideways) == "i will walk east"  # the sector of the displacement, not the signs of its axes
    assert narrate(walk([(32, 32), (33, 33), (34, 34), (35, 34)])) == "i will walk south east"  # 3 east, 2 south
    turn = [crafter_state(), crafter_state()]
    turn[1][envs.CRAFTER_STATE["facing"]] = (-1, 0)
    assert narrate(turn) == "i will turn west"  # a move into a tree: no step, but it now faces west
    sleep = [at(crafter_state(energy=3), 32, 32), at(crafter_state(energy=3), 32, 32, True),
             at(crafter_state(energy=9), 32, 32, True), at(crafter_state(energy=9, wake_up=1), 32, 32)]
    assert narrate(sleep) == "i will stay in place and fall asleep then wake up"
    assert narrate(sleep[1:3]) == "i will keep sleeping"
    near = {(0, -1): "zombie"}
    zombie = [crafter_state(), crafter_state(view=near), crafter_state(view=near, health=7),
              crafter_state(view=near, health=5), crafter_state(defeat_zombie=1, health=5)]
    assert narrate(zombie) == ("i will stay in place and come next to a zombie then lose health to a zombie twice "
                               "then defeat a zombie")
    hunger = [crafter_state(food=0), crafter_state(food=0, health=8), crafter_state(food=0, health=0)]
    assert narrate(hunger) == "i will stay in place and lose health from hunger twice and die"
    lava = [crafter_state(view={(1, 0): "lava"}), at(crafter_state(health=0), 33, 32)]
    assert narrate(lava) == "i will walk east and lose health to lava and die"
    assert narrate([at(crafter_state(health=5), 32, 32), at(crafter_state(health=6), 31, 32)]) == \
        "i will walk west and regain health"


def test_crafter_narrator_says_at_least_4_words_from_its_closed_vocabulary():
    env, rng = envs.Crafter(1), np.random.default_rng(0)
    _, states = crafter_rollout(env, rng.integers(17, size=2000))
    said = set()
    for start in rng.integers(0, len(states) - 16, size=400):
        sentence = narrators.narrate_crafter(states[start:start + rng.integers(1, 17)])
        assert len(sentence.split()) >= 4
        narrators.CRAFTER_VOCAB.encode(sentence)  # a word outside the vocabulary raises KeyError
        said.add(sentence)
    assert len(said) > 40  # the narrations vary: one constant sentence cannot match them


def test_conv_encoder_decoder_shapes_and_gradients():
    space = envs.Crafter(0).observation_space
    enc, dec = S.ConvEncoder(space, 32, 24, depth=4), S.ConvDecoder(space, 40, 32, depth=4)
    assert [m.out_channels for m in enc.net if isinstance(m, torch.nn.Conv2d)] == [4, 8, 16, 32]  # 64 -> 4x4
    obs = {"image": torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)}
    embed = enc(obs)
    assert embed.shape == (2, 3, 24)
    feat = torch.randn(2, 3, 40)
    assert dec.mean(feat).shape == (2, 3, 64, 64, 3)
    nll = dec.nll(feat, obs)
    assert nll.shape == (2, 3)
    (nll.mean() + embed.square().mean()).backward()
    for name, p in [*enc.named_parameters(), *dec.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # the likelihood is DreamerV3's: the squared error of pixels in [0, 1], summed
    target = dec.mean(feat).detach().clamp(0, 1)
    obs_exact = {"image": (target * 255).round().to(torch.uint8)}
    assert dec.nll(feat, obs_exact).max() < 0.01 * nll.min()


def test_crafters_translator_trains_on_nearly_every_window_of_a_replayed_chunk():
    cfg, rng = S.parse_config(["--env", "crafter"]), np.random.default_rng(0)
    is_first = np.zeros((cfg.batch, cfg.seq_len), dtype=bool)
    is_first[:, 0] = True
    cuts = [len(S.cut_windows(is_first, cfg.window, rng)) for _ in range(200)]  # ~130 windows up to 16 in 16 x 64
    left_out = np.mean([max(0, n - cfg.trans_windows) / n for n in cuts])  # train_step's subset drops the rest
    assert left_out < 0.05


def test_the_paper_scale_preset_builds_on_cpu():
    cfg = S.parse_config(["--env", "crafter", "--scale", "paper"])
    assert (cfg.deter, cfg.cnn_depth, cfg.train_every, cfg.env_steps) == (S.PAPER_SCALE["deter"],
            S.PAPER_SCALE["cnn_depth"], 2, 1_000_000)
    import dataclasses
    with torch.device("meta"):  # sizes only: no memory for the weights
        wm = S.make_world_model(S.ENVS["crafter"], envs.Crafter(0), dataclasses.replace(cfg, device="meta"))
    assert 50e6 < sum(p.numel() for p in wm.parameters()) < 200e6
    assert S.parse_config(["--env", "crafter", "--scale", "paper", "--deter", "512"]).deter == 512  # a flag wins


TINY_CRAFTER = ["--env", "crafter", "--env-steps", "400", "--prefill", "200", "--train-every", "10",
                "--eval-steps", "400", "--eval-episodes", "1", "--log-every", "10", "--max-tokens", "40",
                "--cnn-depth", "4", "--horizon", "5", "--window", "8"]


def test_crafter_smoke_run_trains_online_scores_plans_and_refuses(tmp_path):
    run_dir = str(tmp_path / "cr")
    first = run_cli(*TINY, *TINY_CRAFTER, "--run-dir", run_dir, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    last = first.stdout.strip().splitlines()[-1]
    assert last.startswith("final plan BLEU-4") and "best constant sentence" in last and "% of plans" in last
    assert "said before acting" in first.stdout
    for name in ("somniloquy.pt", "metrics.jsonl", "plan_bleu.png", "plans.png", "report.json"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    assert not os.path.exists(os.path.join(run_dir, "replay.npz"))  # an online run keeps its replay in resume.pt only
    evals = [r for r in map(json.loads, open(os.path.join(run_dir, "metrics.jsonl"))) if "plan_bleu4" in r]
    assert [r["env_steps"] for r in evals] == [400] and 0 <= evals[0]["constant_bleu4"] <= 1
    again = run_main(*TINY, *TINY_CRAFTER, "--run-dir", run_dir, cwd=tmp_path)
    assert again.returncode == 0 and "reusing the trained run" in again.stdout, again.stderr
    for args in (["--env", "teleport", "--world-model", os.path.join(run_dir, "somniloquy.pt")],
                 [*TINY_CRAFTER, "--world-seed", "1", "--world-model", os.path.join(run_dir, "somniloquy.pt")]):
        refused = run_main(*TINY, *args, cwd=tmp_path)
        assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr


@pytest.mark.parametrize("env_args", [TINY_TELEPORT, TINY_CRAFTER], ids=["teleport", "crafter"])
def test_an_evaluation_draws_nothing_from_the_training_runs_random_stream(tmp_path, env_args):
    # training samples latents and dropout from torch's global generator: an evaluation that drew from it too
    # would make --eval-steps / --eval-episodes change the training run that follows it
    torch.manual_seed(0)
    run = S.Run(tiny_config(*env_args), S.ENVS[env_args[1]], str(tmp_path))
    before = torch.get_rng_state()
    run.evaluate()
    assert torch.equal(torch.get_rng_state(), before)


@pytest.mark.parametrize("args", [["--env", "minecraft"], ["--env", "crafter", "--world-seed", "one"],
                                  ["--env", "crafter", "--world-seed", "1.5"]])
def test_crafter_bad_input_exits_2_without_traceback_or_files(tmp_path, args):
    result = run_main(*args, "--run-dir", str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr and "error" in result.stderr
    assert not result.stderr.startswith("usage") or result.stderr.startswith("usage: somniloquy.py")  # not pytest
    assert not os.path.exists(tmp_path / "run")


# --- AI2THOR -----------------------------------------------------------------------------------------------
# The Unity simulator cannot be downloaded here, so envs.Thor is tested against ScriptedThorController: a
# SCRIPTED STAND-IN for ai2thor's Controller, not the simulator. It starts from the real initial object
# metadata of FloorPlan10 (fixtures/thor_floorplan10.json, extracted from the procthor package, its source
# named inside) and answers with real ai2thor.server.Event objects, moving the agent on a 0.25 m grid and
# changing objects by simple rules. test_thor_on_the_real_simulator runs where a build exists.

THOR_FIXTURE = json.load(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures",
                                           "thor_floorplan10.json")))


def thor_object(objects, object_type):
    return next(o for o in objects if o["objectType"] == object_type)


class ScriptedThorController:
    """A scripted stand-in for ai2thor.controller.Controller (NOT the simulator): FloorPlan10's real initial object
    metadata, an agent on a 0.25 m grid that sees objects within 1.5 m and 60 degrees of its heading (none inside a
    closed fridge, drawer or cabinet), and objects changed by simple rules (slicing needs a knife in hand, as in the
    simulator; slices and the cracked egg appear as objects of their own)."""

    start = (0.0, -1.25, 90.0)  # x, z, heading: where the fixture's object distances place FloorPlan10's start
    frame_size = 96  # not 64: envs.Thor resizes, as it does the simulator's 300 x 300 frames

    def __init__(self):
        self.actions = []  # what envs.Thor asked of it

    def reset(self, scene):
        assert scene == "FloorPlan10"
        self.x, self.z, self.heading = self.start
        self.objects, self.held = [dict(o) for o in THOR_FIXTURE["objects"]], None
        self.gone = set()  # sliced and cracked objects, replaced by their pieces
        return self.event("Initialize", True)

    def step(self, action, objectId=None, **args):
        # the arguments ai2thor's Controller.step requires of each action (it refuses others): envs.Thor must send them
        assert (objectId is not None) == (action in envs.THOR_TARGETS), (action, objectId)
        needs = {"moveMagnitude"} if action == "ThrowObject" or action.startswith("MoveHeld") else set()
        assert set(args) == needs, (action, args)
        self.actions.append((action, objectId))
        target = next((o for o in self.objects if o["objectId"] == objectId), None)
        return self.event(action, self.apply(action, target))

    def apply(self, action, o):
        held = next((h for h in self.objects if h["objectId"] == self.held), None)
        if action.startswith("Move") and not action.startswith("MoveHeld"):
            turn = {"MoveAhead": 0, "MoveRight": 90, "MoveBack": 180, "MoveLeft": 270}[action]
            x = self.x + 0.25 * np.sin(np.radians(self.heading + turn))
            z = self.z + 0.25 * np.cos(np.radians(self.heading + turn))
            if not (-2.5 <= x <= 1.25 and -2.5 <= z <= 3.0):
                return False  # a wall
            self.x, self.z = round(x, 2), round(z, 2)
        elif action.startswith("Rotate"):
            self.heading = (self.heading + (90 if action == "RotateRight" else -90)) % 360
        elif action == "PickupObject":
            if held is not None or not o["pickupable"]:
                return False
            o["isPickedUp"], self.held = True, o["objectId"]
            o["position"] = {"x": self.x + 0.3 * np.sin(np.radians(self.heading)), "y": 0.9,
                             "z": self.z + 0.3 * np.cos(np.radians(self.heading))}  # held before the camera
        elif action in ("PutObject", "DropHandObject", "ThrowObject"):
            if held is None or (action == "PutObject" and not o["receptacle"]):
                return False
            held["isPickedUp"], self.held = False, None
            ahead = (self.x + 0.5 * np.sin(np.radians(self.heading)), self.z + 0.5 * np.cos(np.radians(self.heading)))
            held["position"] = dict(o["position"]) if o else {"x": ahead[0], "y": 0.0, "z": ahead[1]}  # on the floor
            held["parentReceptacles"] = [o["objectId"]] if o else None
        elif action in ("OpenObject", "CloseObject"):
            o["isOpen"] = action == "OpenObject"
        elif action in ("ToggleObjectOn", "ToggleObjectOff"):
            o["isToggled"] = action == "ToggleObjectOn"
        elif action in ("SliceObject", "BreakObject"):
            if action == "SliceObject" and (held is None or "Knife" not in held["objectType"]):
                return False
            o["isSliced" if action == "SliceObject" else "isBroken"] = True
            piece = {"Egg": "EggCracked"}.get(o["objectType"], o["objectType"] + "Sliced")
            if piece in envs.THOR_TYPES:
                self.gone.add(o["objectId"])
                self.objects += [{**o, "objectId": f"{o['objectId']}|{piece}_{i}", "objectType": piece,
                                  "sliceable": False, "breakable": False, "pickupable": True, "isSliced": False,
                                  "isBroken": False} for i in range(2 if action == "SliceObject" else 1)]
        elif action.startswith("MoveHeld"):
            return held is not None
        return True  # LookUp, LookDown, Done

    def event(self, action, success):
        from ai2thor.server import Event
        closed = {o["objectId"] for o in self.objects if o["openable"] and not o["isOpen"]}
        for o in self.objects:
            dx, dy, dz = o["position"]["x"] - self.x, o["position"]["y"] - 0.9, o["position"]["z"] - self.z
            o["distance"] = float(np.sqrt(dx * dx + dy * dy + dz * dz))
            angle = (np.degrees(np.arctan2(dx, dz)) - self.heading + 180) % 360 - 180
            o["visible"] = bool(o["isPickedUp"] or o["distance"] <= 1.5 and abs(angle) <= 60 and o["objectId"] not in
                                self.gone and not set(o["parentReceptacles"] or ()) & closed)  # held: in view
        held = next((o for o in self.objects if o["objectId"] == self.held), None)
        event = Event({"screenWidth": self.frame_size, "screenHeight": self.frame_size,
                       "objects": copy.deepcopy(self.objects),  # each event its own, as the simulator's
                       "agent": {"position": {"x": self.x, "y": 0.9, "z": self.z}, "rotation": {"x": 0.0,
                                 "y": self.heading, "z": 0.0}, "cameraHorizon": 0.0},
                       "inventoryObjects": [{"objectId": held["objectId"], "objectType": held["objectType"]}]
                       if held else [], "lastAction": action, "lastActionSuccess": success, "errorMessage": ""})
        seen = sum(o["visible"] for o in self.objects)
        event.frame = np.zeros((self.frame_size, self.frame_size, 3), np.uint8)
        event.frame[..., 0] = int(self.heading / 360 * 255)  # a picture that changes with what the agent does
        event.frame[: 8 * seen, :, 1] = 200
        event.frame[:, : int(25 * (self.x + 2.5)), 2] = int(45 * (self.z + 2.5))  # x <= 1.25, z <= 3
        return event

    def stop(self):
        pass


def scripted_thor():
    env = envs.Thor(controller=ScriptedThorController())
    env.reset()
    return env


def thor_act(env, *names):
    """Steps envs.Thor through named actions: (rewards, terminated flags, narrator states incl. the start's)."""
    states, rewards, ends = [env._observe(env._event)[1]["narrator_state"]], [], []
    for name in names:
        _, reward, terminated, truncated, info = env.step(envs.THOR_ACTIONS.index(name))
        states.append(info["narrator_state"])
        rewards.append(reward)
        ends.append((terminated, truncated))
    return rewards, ends, np.array(states)


def test_thor_targets_the_nearest_visible_object_of_its_kind_on_floorplan10_metadata():
    from ai2thor.server import Event
    event = Event({"screenWidth": 300, "screenHeight": 300, **THOR_FIXTURE})  # the scene as the simulator starts it
    objects = event.metadata["objects"]
    assert len(objects) == 67 and len({o["objectType"] for o in objects if o["pickupable"]}) == 27
    assert envs.thor_target(objects, "PickupObject") == "Pan|+00.85|+00.95|-01.08"  # 0.87 m; the cup: 1.18 m
    assert envs.thor_target(objects, "OpenObject") == "Microwave|+01.04|+01.68|-01.30"  # nearer than 3 cabinets
    assert envs.thor_target(objects, "ToggleObjectOn") == "CoffeeMachine|+00.89|+00.90|-02.13"
    assert envs.thor_target(objects, "PutObject") == "StoveBurner|+00.84|+00.92|-01.10"
    assert envs.thor_target(objects, "SliceObject") is None and envs.thor_target(objects, "CloseObject") is None
    assert event.get_object("Pan|+00.85|+00.95|-01.08")["objectType"] == "Pan"


def test_thor_object_action_with_nothing_of_its_kind_in_view_is_a_no_op():
    env = scripted_thor()
    before = copy.deepcopy(env._event.metadata["objects"])
    rewards, _, states = thor_act(env, "SliceObject", "CloseObject")
    assert env.controller.actions == [("Done", None), ("Done", None)]
    assert rewards == [0.0, 0.0] and not states[1:, envs.THOR_STATE["success"]].any()
    assert env._event.metadata["objects"] == before
    thor_act(env, "PickupObject")  # the pan: now in hand, in view, the nearest receptacle
    objects = env._event.metadata["objects"]
    assert thor_object(objects, "Pan")["isPickedUp"] and thor_object(objects, "Pan")["visible"]
    targets = {envs.thor_target(objects, a) for a in envs.THOR_TARGETS} - {None}
    assert "StoveBurner|+00.84|+00.92|-01.10" in targets and "Pan|+00.85|+00.95|-01.08" not in targets
    assert narrators.narrate_thor(states).endswith("i will not interact")


def test_thor_rewards_each_object_type_once_and_ends_when_all_are_picked_up():
    env = scripted_thor()
    rewards, ends, states = thor_act(env, "PickupObject", "DropHandObject", "PickupObject")
    assert env.controller.actions[0] == ("PickupObject", "Pan|+00.85|+00.95|-01.08")
    assert rewards == [1.0, 0.0, 0.0]  # the pan again earns nothing
    assert S.types_picked_up({"narrator_state": states}) == ["Pan"]  # what the evaluator reports as unlocked
    assert len(env.to_pick) == 33 and not any(t for t, _ in ends)  # 27 types, 5 kinds of slice, the cracked egg
    env.reset()
    rewards, _, _ = thor_act(env, "PickupObject")
    assert rewards == [1.0]  # a new episode rewards the pan again
    env.reset()
    env.to_pick = {"Pan", "Cup"}
    rewards, ends, _ = thor_act(env, "PickupObject", "DropHandObject", "RotateRight", "RotateRight", "RotateRight",
                                "RotateRight", "PickupObject")
    assert ends[-1] == (False, False) and env.controller.actions[-1][1].startswith("Pan")  # the pan is nearer
    env.reset()
    env.to_pick, env.max_steps = {"Pan"}, 3
    _, ends, _ = thor_act(env, "PickupObject")
    assert ends == [(True, False)]  # every pickupable type picked up: terminated
    env.reset()
    _, ends, _ = thor_act(env, "LookUp", "LookDown", "LookUp")
    assert ends == [(False, False), (False, False), (False, True)]  # the time limit: truncated


def thor_row(x, z, action="Done", success=True, touched=None, receptacle=None, held=None):
    """A narrator state (envs.THOR_STATE) made by hand: the agent at (x, z) after ``action``."""
    return [x, z, 90.0, envs.THOR_ACTIONS.index(action) if action != "Done" else 0, success,
            envs.thor_type_id(touched), envs.thor_type_id(receptacle), envs.thor_type_id(held)]


def test_thor_narrator_on_scripted_sequences():
    stove, fridge = narrators.THOR_LANDMARKS["stove"], narrators.THOR_LANDMARKS["fridge"]
    still = [thor_row(*stove)]
    verbs = [("PickupObject", "Apple", None, "Apple"), ("PutObject", "Apple", "Fridge", None),
             ("PutObject", "Apple", "CounterTop", None), ("DropHandObject", "Apple", None, None),
             ("ThrowObject", "Mug", None, None), ("OpenObject", "Microwave", None, None),
             ("CloseObject", "Microwave", None, None), ("SliceObject", "Bread", None, "Knife"),
             ("BreakObject", "Egg", None, None), ("ToggleObjectOn", "StoveKnob", None, None),
             ("ToggleObjectOff", "StoveKnob", None, None), ("PickupObject", "EggCracked", None, "EggCracked"),
             ("PickupObject", "AppleSliced", None, "AppleSliced")]
    states = still + [thor_row(*stove, a, True, o, r, h) for a, o, r, h in verbs]
    assert narrators.narrate_thor(states) == (
        "by the stove i will pick up the apple then put the apple in the fridge then put the apple on the counter top "
        "then drop the apple then throw the mug then open the microwave then close the microwave then slice the "
        "bread then break the egg then turn on the stove knob then turn off the stove knob then pick up the cracked "
        "egg then pick up the apple slice")
    # the action recorded on the first state was taken before the window; failed actions are not said
    assert narrators.narrate_thor([thor_row(*stove, "PickupObject", True, "Apple", None, "Apple"),
                                   thor_row(*stove, "OpenObject", False)]) == "by the stove i will not interact"
    twice = [thor_row(*stove)] + [thor_row(*stove, "OpenObject", True, "Fridge")] * 2
    assert narrators.narrate_thor(twice) == "by the stove i will open the fridge twice"
    # a walk across the kitchen, from the stove to the fridge along x = 0.5: each landmark said once, in order,
    # interleaved with what the agent does on the way
    walk = [thor_row(0.5, z) for z in np.arange(-1.25, 1.26, 0.25)]
    assert narrators.narrate_thor(walk) == \
        "by the stove i will walk to the toaster then walk to the fridge and not interact"
    walk[6] = thor_row(0.5, 0.25, "OpenObject", True, "Cabinet")  # on the way, after reaching the toaster
    assert narrators.narrate_thor(walk) == \
        "by the stove i will walk to the toaster then open the cabinet then walk to the fridge"
    # hysteresis: pacing on the line between the stove and the sink never says a walk
    middle = (np.array(stove) + narrators.THOR_LANDMARKS["sink"]) / 2
    pace = [thor_row(middle[0] + dx, middle[1]) for dx in (0, 0.25, -0.25, 0.25, -0.25, 0)]
    assert " walk " not in narrators.narrate_thor(pace)
    assert narrators.narrate_thor([thor_row(*fridge)]) == "by the fridge i will not interact"


def test_thor_landmarks_are_where_floorplan10_has_them():
    def xz(o):
        return np.array([o["position"]["x"], o["position"]["z"]])
    objects = THOR_FIXTURE["objects"]
    burners = np.mean([xz(o) for o in objects if o["objectType"] == "StoveBurner"], axis=0)
    chairs = np.mean([xz(o) for o in objects if o["objectType"] == "Chair"], axis=0)
    near_window = min((o for o in objects if o["objectType"] == "Window"), key=lambda o: abs(o["position"]["x"]))
    expected = {"fridge": xz(thor_object(objects, "Fridge")), "stove": burners,
                "sink": xz(thor_object(objects, "Sink")),
                "coffee machine": xz(thor_object(objects, "CoffeeMachine")),
                "toaster": xz(thor_object(objects, "Toaster")), "shelves": xz(thor_object(objects, "ShelvingUnit")),
                "chairs": chairs, "garbage can": xz(thor_object(objects, "GarbageCan")), "window": xz(near_window)}
    assert set(expected) == set(narrators.THOR_LANDMARKS)
    for name, spot in expected.items():
        assert np.allclose(narrators.THOR_LANDMARKS[name], spot, atol=0.01), name


def test_thor_env_narrates_what_the_agent_did_in_the_scripted_kitchen():
    env = scripted_thor()
    _, _, states = thor_act(env, "PickupObject", "PutObject", "RotateRight", *["MoveAhead"] * 5)  # south, 1.25 m
    said = narrators.narrate_thor(states)
    assert said == \
        "by the sink i will pick up the pan then put the pan on the stove burner then walk to the window", said
    assert states[2, envs.THOR_STATE["receptacle"]] == envs.thor_type_id("StoveBurner")


def test_thor_narrations_of_random_play_use_the_closed_vocabulary():
    env, rng = scripted_thor(), np.random.default_rng(0)
    _, _, states = thor_act(env, *(envs.THOR_ACTIONS[a] for a in rng.integers(0, len(envs.THOR_ACTIONS), 300)))
    for start in range(0, 300, 16):
        said = narrators.narrate_thor(states[start:start + 16])
        assert len(said.split()) >= 4 and narrators.THOR_VOCAB.decode(narrators.THOR_VOCAB.encode(said)[1:]) == said


def test_thor_passes_the_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env
    check_env(envs.Thor(controller=ScriptedThorController()), skip_render_check=True)


def test_thor_smoke_run_through_the_online_loop_with_the_scripted_stand_in(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(envs, "start_thor", lambda executable=None: ScriptedThorController())
    monkeypatch.setattr(envs.Thor, "max_steps", 40)  # short episodes: the evaluation plays whole ones
    run_dir = str(tmp_path / "thor")
    args = [*TINY, *TINY_CRAFTER[2:], "--env", "thor", "--env-steps", "300", "--eval-steps", "300",
            "--train-every", "20", "--run-dir", run_dir]
    assert S.main(args) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("final plan BLEU-4") and "object types picked up" in last
    for name in ("somniloquy.pt", "metrics.jsonl", "plan_bleu.png", "plans.png", "report.json"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    thor = envs.Thor(controller=ScriptedThorController())
    randoms = S.explore(thor, 120, np.random.default_rng(0), True, "random", 3)
    returns = [r["reward"].sum() for r in randoms]  # +1 per type first held: return = types held
    assert sum(returns) > 0 and returns == [len(S.types_picked_up(r)) for r in randoms]
    assert S.main(args) == 0 and "reusing the trained run" in capsys.readouterr().out


def test_thor_without_a_simulator_build_exits_2_with_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    result = run_cli("--env", "thor", "--thor-executable", str(tmp_path / "no-build"), "--run-dir",
                     str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr and os.listdir(tmp_path) == []
    assert result.stderr.startswith("error: no AI2THOR simulator build at --thor-executable") and \
        len(result.stderr.strip().splitlines()) == 1 and "--thor-executable" in result.stderr
    import ai2thor.controller

    def no_download(**kwargs):  # what ai2thor raises where it cannot reach its download host (measured)
        raise ValueError("Invalid commit_id: f0825767cd50d69f666c7f282e54abfe58f1e917 - no build exists for "
                         "arch=Linux platforms=CloudRendering")
    monkeypatch.setattr(ai2thor.controller, "Controller", no_download)
    monkeypatch.chdir(tmp_path)
    assert S.main(["--env", "thor"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no AI2THOR simulator build could be started") and "--thor-executable" in err
    assert os.listdir(tmp_path) == []  # no run directory


def test_thor_refuses_what_it_cannot_run_with_a_clear_message(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)  # a given build starts as an X11 program: it needs a display
    with pytest.raises(envs.SimulatorUnavailable, match="no DISPLAY is set"):
        envs.start_thor(sys.executable)

    class OtherScene(ScriptedThorController):  # a scene holding an object type the narrator has no words for
        def reset(self, scene):
            super().reset(scene)
            self.objects.append({**THOR_FIXTURE["objects"][0], "objectId": "Toilet|1", "objectType": "Toilet"})
            return self.event("Initialize", True)
    with pytest.raises(ValueError, match="Toilet"):
        envs.Thor(controller=OtherScene()).reset()


@pytest.mark.skipif(not os.environ.get("THOR_EXECUTABLE"),
                    reason="no AI2THOR simulator build here: set THOR_EXECUTABLE to one to run this test")
def test_thor_on_the_real_simulator():
    from gymnasium.utils.env_checker import check_env
    env = envs.Thor(os.environ["THOR_EXECUTABLE"])
    obs, info = env.reset()
    assert obs["image"].shape == (64, 64, 3) and len(env.to_pick) == 33
    rng, states = np.random.default_rng(0), [info["narrator_state"]]
    for a in rng.integers(0, env.action_space.n, 100):
        obs, reward, terminated, truncated, info = env.step(a)
        states.append(info["narrator_state"])
    assert len(narrators.narrate_thor(np.array(states[:16])).split()) >= 4
    check_env(env, skip_render_check=True)
    env.close()


def test_a_checkpoint_saved_before_a_setting_existed_counts_as_trained_with_its_default(tmp_path):
    cfg = tiny_config()
    saved = {k: getattr(cfg, k) for k in S.WORLD_MODEL_KEYS if k != "prior_components"}
    assert S.settings_diff(saved, cfg, S.WORLD_MODEL_KEYS) == []
    asked = S.parse_config(TINY + ["--prior-components", "3"])
    assert S.settings_diff(saved, asked, S.WORLD_MODEL_KEYS) == ["--prior-components 1 (asked 3)"]
    teleport = S.parse_config(["--env", "teleport"])
    saved = {k: getattr(teleport, k) for k in S.ONLINE_KEYS if k != "prior_components"}
    assert S.settings_diff(saved, teleport, S.ONLINE_KEYS) == []
    mixture = S.parse_config(["--env", "teleport", "--prior-components", "4"])
    assert S.settings_diff(saved, mixture, S.ONLINE_KEYS) == ["--prior-components 1 (asked 4)"]
    # a model saved with settings since removed (a teleporter mixture trained with the research options) still loads
    wm, cfg = tiny_world_model("teleport", "--prior-components", "4")
    old = S.saved_model(cfg, S.WORLD_MODEL_KEYS, wm)
    old["settings"].update(relaxed_wta=0.05, relaxed_wta_steps=20_000, nonsaturating_prior=True, free_bits_dyn=None,
                           free_bits_on="mixture", prior_autoregressive=0, keep_replay=True)
    torch.save(old, tmp_path / "old.pt")
    loaded, _, adopted = S.load_world_model(str(tmp_path / "old.pt"), cfg, S.ENVS["teleport"])
    assert adopted == cfg and type(loaded.rssm) is S.MixturePriorRSSM
    assert all(torch.equal(a, b) for a, b in zip(wm.state_dict().values(), loaded.state_dict().values()))


# --- benchmarks --------------------------------------------------------------------------------------------


def test_benchmark_combine_tables_finished_results_and_refuses_what_it_cannot(tmp_path, monkeypatch):
    """--combine (runs of one world and setting per session) gives one table; a source run with flags for
    somniloquy.py is its own setting, not another seed of the default; a missing source, or a --tag that would
    overwrite one, is refused with exit 2 before anything is written."""
    monkeypatch.syspath_prepend(os.path.join(os.path.dirname(os.path.abspath(__file__)), "benchmark"))
    import crafter_plans
    monkeypatch.setattr(crafter_plans, "OUT", str(tmp_path))

    def source(tag, world, plan, flags=()):
        final = {"plan_bleu4": plan, "constant_bleu4": 0.4, "constant_share": 0.3, "exact_match": 0.4, "return": 2.0,
                 "achievements": 3.0, "unlocked": ["collect_wood"], "skill": crafter_plans.skill(plan, 0.4),
                 "ceiling_bleu4": 0.9, "posterior_bleu4": 0.8, "random_return": 1.5, "random_achievements": 2.5,
                 "shortfall": {"reading": 0.2, "imagination": 0.1, "chance": 0.1}}
        curve = [{"env_steps": s, **{k: final[k] for k in crafter_plans.CURVE}} for s in (10_000, 20_000)]
        run = {"setting": "gradients on", "world": world, "machine": f"machine {tag}", "wall_s": 60.0,
               "train_s": 60.0, "peak_mb": 2000, "final": final, "curve": curve}
        json.dump({"machine": run["machine"], "jobs": 1, "extra_flags": list(flags), "results": [run]},
                  open(tmp_path / f"crafter-{tag}.json", "w"))

    source("w0", 0, 0.6), source("w1", 1, 0.7), source("x0", 0, 0.5, ["--cnn-depth", "16"])
    for argv in (["--combine", "w0", "w9"], ["--combine", "w0", "w1", "--tag", "w1"]):
        monkeypatch.setattr(sys, "argv", ["crafter_plans.py", *argv])
        with pytest.raises(SystemExit) as exit_:
            crafter_plans.main()
        assert exit_.value.code == 2
    assert sorted(os.listdir(tmp_path)) == ["crafter-w0.json", "crafter-w1.json", "crafter-x0.json"]
    monkeypatch.setattr(sys, "argv", ["crafter_plans.py", "--combine", "w0", "w1", "x0"])
    crafter_plans.main()
    table = (tmp_path / "crafter.md").read_text()
    assert "| gradients on | 2 | 0.650 ± 0.050 | 0.42 ± 0.08 |" in table  # the two worlds' mean +- std
    assert "| gradients on, --cnn-depth 16 | 1 | 0.500 ± 0.000 |" in table
    assert table.count("machine w0 |") == 1 and "World 1:" in table
    assert json.load(open(tmp_path / "crafter.json"))["machine"] == "several machines, named in each row"
    assert (tmp_path / "crafter.png").exists()
