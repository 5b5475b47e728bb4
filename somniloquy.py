"""Somniloquy in one file: a DreamerV3 world model that learns to say, in words, what its latent plans mean.

Paper: "Translating Latent State World Model Representations into Natural Language" (Somniloquy).
A transformer *translator* reads a sequence of RSSM latent states s_hat_{0:M} and writes the sentence a
rule-based narrator would say about the true states behind them (Section 4, Algorithm 1). It is trained in
the same update as the world model, and its loss may shape the latents (option (a), the default) or not
(option (b), ``--detach-translator``). The same translator turns a language goal into a reward: a latent
state is rewarded when the translation of the plan up to it first contains the goal (Section 5), so a
policy can be trained inside the frozen world model with no reward from the environment (Algorithm 2).
On the stochastic teleporter the whole agent is trained online on the task reward, and the translations of
sampled plans are compared with the true teleporter probabilities (research questions 2 and 3).

Run:
    python somniloquy.py --env babyai                               # 50K random steps -> world model
    python somniloquy.py --env babyai --goal "go to the blue ball"  # ... then a policy for the goal
    python somniloquy.py --env teleport                             # online training, TVD of sampled plans

Shape letters used in comments:
    B batch of sequences    T time steps of a replayed chunk   S stochastic groups   K classes per group
    D deter (size of h)     F feat = D + S*K                   E encoder embedding   A actions
    W translation windows   M latent steps of a window         N tokens of a sentence   V vocabulary
    d translator width      H imagination horizon (attention heads, inside attention)
    R, P decoding grid: P sentences (e.g. the prefixes of a plan) for each of R latent sequences

Contents (top to bottom, leaves before what uses them):
    1. Config (every field is a command-line flag; its help text is the field's comment)
    2. Math helpers: symlog, two-hot, lambda-return, sinusoidal positions
    3. Networks: MLP, grid encoder/decoder, LayerNorm GRU, RSSM, heads, actor, translator (Section 4)
    4. Replay buffer and translation windows (Algorithm 1, lines 7, 10, 14)
    5. World-model + translator training (Algorithm 1, lines 9-20)
    6. Language goal -> reward, and the actor-critic trained in imagination (Section 5, Algorithm 2), also
       from replayed posterior states on the learned reward (online DreamerV3)
    7. Evaluators: held-out windows, real-env success, plan translation vs execution (suppl. Algorithm 1),
       the TVD of teleport outcomes read from translations of sampled plans (suppl. Algorithm 2)
    8. Exploration, checkpoints, the two BabyAI phases, online training on the teleporter, main()
"""

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from sacrebleu.metrics import BLEU
from tqdm import tqdm

import envs
import narrators
from narrators import BOS, EOS, PAD

logging.getLogger("sacrebleu").setLevel(logging.ERROR)  # it warns on every sentence-level score


# =========================================================================================================
# 1. Config
# =========================================================================================================

def flag(default, help_text, **kw):
    return field(default=default, metadata={"help": help_text, **kw})


@dataclass
class Config:
    env: str = flag("babyai", "environment: babyai (language goals, Algorithm 2) or teleport (online training, "
                    "TVD)", choices=["babyai", "teleport"])
    layout_seed: int = flag(100, "BabyAI layout seed (100 holds each of the paper's four goal objects once)")
    seed: int = flag(0, "seed of the exploration policy, the replay sampling and the networks")
    device: str = flag("cpu", "torch device, e.g. cpu or cuda")
    run_dir: str = flag("", "where checkpoints and metrics go (default runs/babyai-layout<layout_seed>, "
                        "runs/teleport[-detached]-seed<seed>)")
    retrain: bool = flag(False, "train a new world model even if the run directory holds one")
    # data (Section 6.1.2: 50K steps of a uniform random policy, no reward, no termination)
    explore_steps: int = flag(50_000, "environment steps of uniform-random exploration to train on")
    eval_windows: int = flag(2000, "held-out windows the translation report is measured on")
    # world model (DreamerV3)
    deter: int = flag(256, "size of the deterministic state h")
    stoch: int = flag(16, "number of categorical latent groups S in z")
    classes: int = flag(16, "classes K per latent group")
    hidden: int = flag(256, "width of the MLPs")
    unimix: float = flag(0.01, "uniform mix into prior and posterior probabilities")
    free_bits: float = flag(1.0, "KL free bits (nats, on the KL summed over groups)")
    beta_pred: float = flag(1.0, "weight of the prediction (reconstruction) loss")
    beta_dyn: float = flag(0.5, "weight of KL(sg(post) || prior)")
    beta_rep: float = flag(0.1, "weight of KL(post || sg(prior))")
    wm_lr: float = flag(3e-4, "world-model and translator learning rate (Adam)")
    batch: int = flag(16, "replayed sequences per update")
    seq_len: int = flag(64, "steps per replayed sequence")
    updates: int = flag(2000, "world-model updates")
    # translator (Section 4)
    d_model: int = flag(128, "translator width d")
    heads: int = flag(4, "attention heads")
    enc_layers: int = flag(2, "transformer encoder layers")
    dec_layers: int = flag(2, "transformer decoder layers")
    ff: int = flag(256, "transformer feed-forward width")
    dropout: float = flag(0.1, "transformer dropout")
    window: int = flag(32, "longest latent window M the translator reads (>= plan horizon + 1)")
    max_tokens: int = flag(96, "longest sentence N in tokens, BOS and EOS included")
    trans_windows: int = flag(48, "windows per update the translator trains on (a random subset of the cut)")
    beta_trans: float = flag(10.0, "weight of the translation loss in the world-model loss")
    detach_translator: bool = flag(False, "option (b): stop translation gradients at the latents")
    # language goal -> reward -> policy (Section 5, Algorithm 2)
    goal: str = flag("", "language goal, e.g. 'go to the blue ball' (empty: train and report the world model only)")
    reward: str = flag("translation", "how imagined states are rewarded: translation (first prefix entailing the "
                       "goal, the paper's), naive (whole plan), extrinsic (reward head on the true goal test)",
                       choices=["translation", "naive", "extrinsic"])
    world_model: str = flag("", "a saved world_model.pt to use (default: the run directory's, trained if missing)")
    policy_updates: int = flag(500, "actor-critic updates inside the frozen world model")
    horizon: int = flag(31, "imagined steps per rollout; also the step limit of real evaluation episodes")
    imag_batch: int = flag(64, "imagined rollouts per policy update, all from the start state")
    actor_lr: float = flag(1e-4, "actor learning rate (Adam)")
    critic_lr: float = flag(1e-4, "critic learning rate (Adam)")
    entropy: float = flag(3e-4, "entropy bonus on the normalised advantage")
    gamma: float = flag(0.997, "discount")
    lam: float = flag(0.95, "lambda of the lambda-returns")
    eval_every: int = flag(25, "policy updates between real-environment evaluations")
    eval_episodes: int = flag(10, "real episodes per evaluation")
    plan_len: int = flag(15, "imagined steps of a plan in the plan-translation evaluation")
    # online training on the stochastic teleporter (Algorithm 1 with acting; research questions 2, 3)
    env_steps: int = flag(30_000, "teleport: environment steps of online training, prefill included")
    prefill: int = flag(2_000, "teleport: uniform-random steps collected before training starts")
    train_every: int = flag(16, "teleport: env steps per update of world model + translator + actor-critic "
                            "(train ratio = batch * seq-len / train-every replayed steps per env step)")
    ac_horizon: int = flag(15, "teleport: imagination horizon of the actor-critic (DreamerV3's 15)")
    tvd_every: int = flag(5_000, "teleport: env steps between TVD evaluations")
    tvd_episodes: int = flag(15, "teleport: real episodes per TVD evaluation")
    tvd_plans: int = flag(30, "teleport: plans with sampled latents drawn from each start state")
    # logging
    log_every: int = flag(50, "updates between metric lines")


# What a saved world model was trained with; a checkpoint that differs in any of these is not reused.
WORLD_MODEL_KEYS = ("env", "layout_seed", "seed", "explore_steps", "deter", "stoch", "classes", "hidden",
                    "unimix", "free_bits", "beta_pred", "beta_dyn", "beta_rep", "wm_lr", "batch", "seq_len",
                    "updates", "d_model", "heads", "enc_layers", "dec_layers", "ff", "dropout", "window",
                    "max_tokens", "trans_windows", "beta_trans", "detach_translator")
# ... and what an online teleporter run was trained with, its actor-critic included.
ONLINE_KEYS = WORLD_MODEL_KEYS + ("env_steps", "prefill", "train_every", "ac_horizon", "actor_lr", "critic_lr",
                                  "entropy", "gamma", "lam")


def parse_config(argv=None) -> Config:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Config):
        name = "--" + f.name.replace("_", "-")
        if f.type is bool or f.type == "bool":
            parser.add_argument(name, action="store_true", help=f.metadata["help"])
        else:
            parser.add_argument(name, type=type(f.default), default=f.default, help=f.metadata["help"],
                                choices=f.metadata.get("choices"))
    args = parser.parse_args(argv)
    cfg = Config(**vars(args))
    positive = ("explore_steps", "eval_windows", "deter", "stoch", "classes", "hidden", "batch", "seq_len",
                "updates", "d_model", "heads", "enc_layers", "dec_layers", "ff", "window", "trans_windows",
                "log_every", "policy_updates", "horizon", "imag_batch", "eval_every", "eval_episodes", "plan_len",
                "env_steps", "prefill", "train_every", "ac_horizon", "tvd_every", "tvd_episodes", "tvd_plans")
    for name in positive:
        if getattr(cfg, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {getattr(cfg, name)}")
    if cfg.d_model % cfg.heads:
        parser.error(f"--d-model ({cfg.d_model}) must be divisible by --heads ({cfg.heads})")
    if cfg.max_tokens < 3:
        parser.error("--max-tokens must be at least 3 (BOS, one word, EOS)")
    if not 0 <= cfg.unimix < 1 or not 0 <= cfg.dropout < 1:
        parser.error("--unimix and --dropout must lie in [0, 1)")
    if cfg.explore_steps < cfg.seq_len:
        parser.error(f"--explore-steps ({cfg.explore_steps}) must be at least --seq-len ({cfg.seq_len})")
    if cfg.env == "teleport" and cfg.goal:
        parser.error("--goal is for --env babyai; the teleporter trains on its task reward")
    if cfg.env == "teleport" and not cfg.seq_len <= cfg.prefill < cfg.env_steps:
        parser.error(f"--prefill ({cfg.prefill}) must be at least --seq-len ({cfg.seq_len}) and below "
                     f"--env-steps ({cfg.env_steps})")
    if cfg.horizon + 1 > cfg.window or cfg.plan_len + 1 > cfg.window:
        parser.error(f"--horizon and --plan-len must be below --window ({cfg.window}): the translator reads "
                     "at most --window latent states")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda asked for, but torch sees no CUDA device")
    return cfg


# =========================================================================================================
# 2. Math helpers
# =========================================================================================================

def symlog(x):
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x):
    return torch.sign(x) * torch.expm1(x.abs())


TWO_HOT_BINS = torch.linspace(-20.0, 20.0, 255)  # in symlog space, DreamerV3's 255 bins


def two_hot(x, bins=TWO_HOT_BINS):
    """Scalars (...) -> (..., 255) weights on the two bins around symlog(x), which decode back to x."""
    y = symlog(x).clamp(bins[0], bins[-1])
    hi = torch.searchsorted(bins, y.contiguous(), right=True).clamp(1, len(bins) - 1)  # (...)
    lo = hi - 1
    w_hi = (y - bins[lo]) / (bins[hi] - bins[lo])  # (...)
    return (F.one_hot(lo, len(bins)) * (1 - w_hi).unsqueeze(-1)
            + F.one_hot(hi, len(bins)) * w_hi.unsqueeze(-1))  # (..., 255)


def two_hot_decode(logits, bins=TWO_HOT_BINS):
    return symexp((logits.softmax(-1) * bins.to(logits.device)).sum(-1))  # (...)


def lambda_return(reward, cont, value, lam=0.95, gamma=0.997):
    """TD(lambda) returns along an imagined trajectory, bootstrapped with the critic.

    Timeline (index = state; the reward of a transition belongs to the state it leads to):
        state      s_0   s_1   s_2  ...  s_H
        reward           r_1   r_2  ...  r_H      r_t: received on arriving in s_t
        cont       c_0   c_1   c_2  ...  c_H      c_t = 0: s_t is terminal
        value      v_0   v_1   v_2  ...  v_H
        R_t = r_{t+1} + gamma * c_{t+1} * ((1 - lam) * v_{t+1} + lam * R_{t+1}),   R_H = v_H
    reward, cont, value: (..., H+1). Returns (..., H), the returns of s_0..s_{H-1}.
    """
    ret = value[..., -1]
    out = []
    for t in reversed(range(reward.shape[-1] - 1)):
        ret = reward[..., t + 1] + gamma * cont[..., t + 1] * ((1 - lam) * value[..., t + 1] + lam * ret)
        out.append(ret)
    return torch.stack(out[::-1], -1)  # (..., H)


def sinusoidal_positions(length, dim):
    pos = torch.arange(length).unsqueeze(1)  # (L, 1)
    freq = torch.exp(torch.arange(0, dim, 2) * (-math.log(10000.0) / dim))  # (dim/2,)
    table = torch.zeros(length, dim)
    table[:, 0::2], table[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
    return table  # (L, dim)


# =========================================================================================================
# 3. Networks
# =========================================================================================================

def mlp(inp, hidden, out, layers=1):
    """DreamerV3 MLP: (Linear -> LayerNorm -> SiLU) x layers -> Linear."""
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden, bias=False), nn.LayerNorm(hidden), nn.SiLU()]
        d = hidden
    return nn.Sequential(*mods, nn.Linear(d, out))


# --- Observation encoder and decoder for a symbolic grid (MiniGrid's 7x7x3 egocentric view) -------------
# Each cell holds (object, colour, state) indices; one-hot is the natural input and a per-cell categorical
# the natural likelihood (no symlog needed on one-hot inputs). Pixel environments swap in a CNN pair with
# the same two methods: encoder(obs) -> (B, T, E) and decoder.nll(feat, obs) -> (B, T).

GRID_CHANNELS = (11, 6, 3)  # object, colour, state index ranges in MiniGrid
N_DIRECTIONS = 4


def grid_one_hot(obs):
    image = obs["image"].long()  # (B, T, 7, 7, 3)
    parts = [F.one_hot(image[..., c], n).flatten(-3) for c, n in enumerate(GRID_CHANNELS)]
    parts.append(F.one_hot(obs["direction"].long(), N_DIRECTIONS))
    return torch.cat(parts, -1).float()  # (B, T, 49*20 + 4)


class GridEncoder(nn.Module):
    def __init__(self, cells, hidden, embed):
        super().__init__()
        self.net = mlp(cells * sum(GRID_CHANNELS) + N_DIRECTIONS, hidden, embed, layers=2)

    def forward(self, obs):
        return self.net(grid_one_hot(obs))  # (B, T, E)


class GridDecoder(nn.Module):
    def __init__(self, feat, hidden, cells):
        super().__init__()
        self.cells = cells
        self.net = mlp(feat, hidden, cells * sum(GRID_CHANNELS) + N_DIRECTIONS, layers=2)

    def nll(self, feat, obs):
        """Negative log-likelihood of the observation, summed over cells and channels: (B, T)."""
        out = self.net(feat)  # (B, T, cells*20 + 4)
        cell_logits, dir_logits = out[..., :-N_DIRECTIONS], out[..., -N_DIRECTIONS:]
        cell_logits = cell_logits.unflatten(-1, (self.cells, sum(GRID_CHANNELS)))  # (B, T, 49, 20)
        image = obs["image"].long().flatten(-3, -2)  # (B, T, 49, 3)
        loss, start = 0.0, 0
        for c, n in enumerate(GRID_CHANNELS):
            logp = cell_logits[..., start:start + n].log_softmax(-1)  # (B, T, 49, n)
            loss = loss - logp.gather(-1, image[..., c:c + 1]).squeeze(-1).sum(-1)  # (B, T)
            start += n
        loss = loss - dir_logits.log_softmax(-1).gather(-1, obs["direction"].long().unsqueeze(-1)).squeeze(-1)
        return loss  # (B, T)


# --- RSSM (DreamerV3): h_t = f(h_{t-1}, z_{t-1}, a_{t-1});  prior p(z_t | h_t);  posterior q(z_t | h_t, x_t)

class LayerNormGRU(nn.Module):
    """DreamerV3's GRU cell: one Linear over [x, h], LayerNorm, update gate biased towards keeping h."""

    def __init__(self, inp, deter):
        super().__init__()
        self.linear = nn.Linear(inp + deter, 3 * deter, bias=False)
        self.norm = nn.LayerNorm(3 * deter)

    def forward(self, x, h):
        reset, cand, update = self.norm(self.linear(torch.cat([x, h], -1))).chunk(3, -1)  # 3 x (B, D)
        reset, update = torch.sigmoid(reset), torch.sigmoid(update - 1)
        return update * torch.tanh(reset * cand) + (1 - update) * h  # (B, D)


class RSSM(nn.Module):
    def __init__(self, embed, actions, cfg: Config):
        super().__init__()
        self.S, self.K, self.D, self.A, self.unimix = cfg.stoch, cfg.classes, cfg.deter, actions, cfg.unimix
        self.img_in = nn.Sequential(nn.Linear(self.S * self.K + actions, cfg.hidden, bias=False),
                                    nn.LayerNorm(cfg.hidden), nn.SiLU())
        self.gru = LayerNormGRU(cfg.hidden, self.D)
        self.prior_net = mlp(self.D, cfg.hidden, self.S * self.K)
        self.posterior_net = mlp(self.D + embed, cfg.hidden, self.S * self.K)

    def logits(self, raw):
        """1% uniform mix into the probabilities, before sampling and before the KL (DreamerV3)."""
        probs = raw.unflatten(-1, (self.S, self.K)).softmax(-1)  # (..., S, K)
        return torch.log((1 - self.unimix) * probs + self.unimix / self.K)  # (..., S, K)

    @staticmethod
    def sample(logits):
        """Straight-through one-hot sample (Gumbel-max), flattened: (..., S, K) -> (..., S*K)."""
        probs = logits.softmax(-1)
        gumbel = -torch.log(-torch.log(torch.rand_like(probs).clamp(1e-20, 1.0)))
        onehot = F.one_hot((logits + gumbel).argmax(-1), logits.shape[-1]).to(probs.dtype)
        return (onehot + probs - probs.detach()).flatten(-2)

    def step(self, h, z, action):
        """One recurrent step: (B, D), (B, S*K), (B, A) one-hot -> h' (B, D)."""
        return self.gru(self.img_in(torch.cat([z, action], -1)), h)

    def prior(self, h):
        return self.logits(self.prior_net(h))  # (..., S, K)

    def observe(self, embed, action, is_first):
        """Posterior pass over a replayed chunk.

        embed (B, T, E), action (B, T, A) one-hot of a_{t-1} (the action that led to x_t), is_first (B, T).
        Where is_first, h, z *and the previous action* are reset to zero, so no information leaks across an
        episode start (forgetting the action is a classic port bug).
        Returns h (B, T, D), z (B, T, S*K), posterior logits (B, T, S, K).
        """
        B, T, _ = embed.shape
        h = embed.new_zeros(B, self.D)
        z = embed.new_zeros(B, self.S * self.K)
        hs, zs, logits = [], [], []
        for t in range(T):
            h, z, post = self.observe_step(h, z, action[:, t], embed[:, t], is_first[:, t])
            hs.append(h), zs.append(z), logits.append(post)
        return torch.stack(hs, 1), torch.stack(zs, 1), torch.stack(logits, 1)

    def observe_step(self, h, z, action, embed, is_first):
        """One filtering step: (B, D), (B, S*K), (B, A), (B, E), (B,) -> h_t, z_t, posterior logits."""
        keep = (1.0 - is_first.float()).unsqueeze(-1)  # (B, 1)
        h = self.step(h * keep, z * keep, action * keep)  # (B, D)
        post = self.logits(self.posterior_net(torch.cat([h, embed], -1)))  # (B, S, K)
        return h, self.sample(post), post

    def open_loop(self, h, z, actions):
        """Open-loop prior rollout: start (W, D), (W, S*K); actions (W, L, A) one-hot -> h, z (W, L, ...)."""
        hs, zs = [], []
        for t in range(actions.shape[1]):
            h = self.step(h, z, actions[:, t])  # (W, D)
            z = self.sample(self.prior(h))  # (W, S*K)
            hs.append(h), zs.append(z)
        return torch.stack(hs, 1), torch.stack(zs, 1)


def kl_categorical(p_logits, q_logits):
    """KL(p || q) of S independent categoricals, summed over groups: (..., S, K) -> (...)."""
    return (p_logits.softmax(-1) * (p_logits - q_logits)).sum((-2, -1))


def kl_losses(post, prior, free_bits):
    """DreamerV3's KL balancing: L_dyn trains the prior towards the posterior, L_rep the posterior towards
    the prior; each is clipped below at ``free_bits`` nats per step, so a KL already that small gives no
    gradient. post, prior (B, T, S, K) -> two scalars."""
    dyn = kl_categorical(post.detach(), prior).clamp(min=free_bits).mean()
    rep = kl_categorical(post, prior.detach()).clamp(min=free_bits).mean()
    return dyn, rep


class TwoHotHead(nn.Module):
    """Reward or critic head: 255-bin two-hot in symlog space, output zero-initialised (predicts 0 at first)."""

    def __init__(self, feat, hidden):
        super().__init__()
        self.net = mlp(feat, hidden, len(TWO_HOT_BINS), layers=2)
        nn.init.zeros_(self.net[-1].weight), nn.init.zeros_(self.net[-1].bias)

    def forward(self, feat):
        return self.net(feat)  # (..., 255) logits

    def loss(self, feat, target):
        return -(two_hot(target, TWO_HOT_BINS.to(feat.device)) * self(feat).log_softmax(-1)).sum(-1)  # (...)

    def predict(self, feat):
        return two_hot_decode(self(feat))  # (...)


class Actor(nn.Module):
    """pi(a_t | s_hat_t) over discrete actions, with DreamerV3's 1% uniform mix."""

    def __init__(self, feat, actions, hidden, unimix=0.01):
        super().__init__()
        self.net, self.actions, self.unimix = mlp(feat, hidden, actions, layers=2), actions, unimix

    def log_probs(self, feat):
        probs = self.net(feat).softmax(-1)  # (..., A)
        return torch.log((1 - self.unimix) * probs + self.unimix / self.actions)  # (..., A)

    def sample(self, feat):
        return torch.multinomial(self.log_probs(feat).exp().reshape(-1, self.actions), 1).view(feat.shape[:-1])

    def greedy(self, feat):
        return self.log_probs(feat).argmax(-1)  # (...)


# --- Translator (Section 4): linear latent embedding f_phi, transformer encoder T_enc, decoder T_dec -----
# Written out instead of nn.Transformer so that decoding can keep a key/value cache: greedy decoding then
# costs one token's compute per step instead of recomputing the whole prefix.

class Attention(nn.Module):
    def __init__(self, d, heads, dropout):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)

    def keys_values(self, context):
        k, v = self.kv(context).unflatten(-1, (2, self.heads, -1)).unbind(-3)  # 2 x (W, L, H, d/H)
        return k.transpose(1, 2), v.transpose(1, 2)  # (W, H, L, d/H)

    def forward(self, x, k, v, mask=None, causal=False):
        q = self.q(x).unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (W, H, Lq, d/H)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).flatten(-2))  # (W, Lq, d)


class TransformerLayer(nn.Module):
    """Pre-norm transformer layer: self-attention, optional cross-attention, feed-forward."""

    def __init__(self, d, heads, ff, dropout, cross):
        super().__init__()
        self.self_attn, self.norm1 = Attention(d, heads, dropout), nn.LayerNorm(d)
        self.cross_attn = Attention(d, heads, dropout) if cross else None
        self.norm2 = nn.LayerNorm(d) if cross else None
        self.ff = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x, causal=False, memory_kv=None, memory_mask=None):
        """x (W, L, d); memory_kv: cross-attention keys/values (W, H, M, d/H) of the encoded latents."""
        y = self.norm1(x)
        x = x + self.drop(self.self_attn(y, *self.self_attn.keys_values(y), causal=causal))
        if self.cross_attn is not None:
            x = x + self.drop(self.cross_attn(self.norm2(x), *memory_kv, mask=memory_mask))
        return x + self.drop(self.ff(x))

    def decode_step(self, x, cache, n, memory_kv, memory_mask):
        """Greedy step n for R x P sentences at once: x (R, P, d) is each sentence's newest token.

        Self-attention has a single query per sentence and reads the keys/values of tokens 0..n from
        ``cache`` (preallocated token-major (N, R, P, H, d/H) buffers, so writing step n is one contiguous
        block); with one query, a broadcast product beats both a fused attention kernel and thousands of tiny
        matmuls. All P sentences of row r share its memory, so cross-attention is one attention with P
        queries per row.
        """
        attn, H = self.self_attn, self.self_attn.heads
        y = self.norm1(x)
        q = attn.q(y).unflatten(-1, (H, -1))  # (R, P, H, d/H)
        k, v = attn.kv(y).unflatten(-1, (2, H, -1)).unbind(-3)  # 2 x (R, P, H, d/H)
        cache["k"][n], cache["v"][n] = k, v
        keys, values = cache["k"][:n + 1], cache["v"][:n + 1]  # (n+1, R, P, H, d/H)
        weights = ((q * keys).sum(-1, keepdim=True) / math.sqrt(q.shape[-1])).softmax(0)  # (n+1, R, P, H, 1)
        x = x + attn.out((weights * values).sum(0).flatten(-2))  # (R, P, d)
        q = self.cross_attn.q(self.norm2(x)).unflatten(-1, (H, -1)).transpose(1, 2)  # (R, H, P, d/H)
        y = F.scaled_dot_product_attention(q, *memory_kv, attn_mask=memory_mask)  # (R, H, P, d/H)
        x = x + self.cross_attn.out(y.transpose(1, 2).flatten(-2))  # (R, P, d)
        return x + self.ff(x)


class Translator(nn.Module):
    """f_trans: latent states s_hat_{0:M} (W, M, F) -> word tokens l_{0:N}."""

    def __init__(self, feat, vocab, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.embed_latent = nn.Linear(feat, d)  # f_phi of Algorithm 1 line 16
        self.embed_token = nn.Embedding(vocab, d)
        self.register_buffer("latent_pos", sinusoidal_positions(cfg.window, d), persistent=False)
        self.register_buffer("token_pos", sinusoidal_positions(cfg.max_tokens, d), persistent=False)
        self.encoder = nn.ModuleList([TransformerLayer(d, cfg.heads, cfg.ff, cfg.dropout, False)
                                      for _ in range(cfg.enc_layers)])
        self.decoder = nn.ModuleList([TransformerLayer(d, cfg.heads, cfg.ff, cfg.dropout, True)
                                      for _ in range(cfg.dec_layers)])
        self.enc_norm, self.dec_norm = nn.LayerNorm(d), nn.LayerNorm(d)
        self.head = nn.Linear(d, vocab)
        self.drop = nn.Dropout(cfg.dropout)

    def encode(self, feats):
        """T_enc (line 17): feats (W, M, F) -> memory (W, M, d).

        The encoder's self-attention is causal: latent m sees latents 0..m only. Then the encoding of a
        prefix s_hat_{0:t+1} is the first t+1 rows of the encoding of the whole plan, so one encoder pass
        serves every prefix the language reward translates (Section 5.1), and padding after a window's end
        never reaches it.
        """
        x = self.drop(self.embed_latent(feats) + self.latent_pos[:feats.shape[1]])  # (W, M, d)
        for layer in self.encoder:
            x = layer(x, causal=True)
        return self.enc_norm(x)

    @staticmethod
    def memory_mask(lengths, M):
        """Which of the M latents each sentence reads: lengths (R,) or (R, P) -> (R, 1, P, M), P = 1 for (R,)."""
        grid = lengths.view(len(lengths), -1)  # (R, P)
        return (torch.arange(M, device=lengths.device) < grid.unsqueeze(-1)).unsqueeze(1)  # (R, 1, P, M)

    def memory_kv(self, memory):
        return [layer.cross_attn.keys_values(memory) for layer in self.decoder]

    def forward(self, feats, lengths, tokens_in):
        """Teacher forcing (line 18): logits (W, N, V) of the next token given the true tokens before it."""
        memory, mask = self.encode(feats), self.memory_mask(lengths, feats.shape[1])
        x = self.drop(self.embed_token(tokens_in) + self.token_pos[:tokens_in.shape[1]])  # (W, N, d)
        for layer, kv in zip(self.decoder, self.memory_kv(memory)):
            x = layer(x, causal=True, memory_kv=kv, memory_mask=mask)
        return self.head(self.dec_norm(x))  # (W, N, V)

    def loss(self, feats, lengths, tokens, buckets=4):
        """Cross-entropy summed over the tokens of a sentence, averaged over sentences (line 19).

        Windows are sorted by sentence length and run in a few buckets, each padded only to its own longest
        sentence and window: the same loss as one padded batch, at a fraction of the compute.
        """
        n_tokens = (tokens != PAD).sum(1)  # (W,)
        total = 0.0
        for idx in torch.argsort(n_tokens).tensor_split(min(buckets, len(tokens))):
            N, M = int(n_tokens[idx].max()), int(lengths[idx].max())
            logits = self(feats[idx, :M], lengths[idx], tokens[idx, :N - 1])  # (w, N-1, V)
            total = total + F.cross_entropy(logits.transpose(1, 2), tokens[idx, 1:N], ignore_index=PAD,
                                            reduction="sum")
        return total / len(tokens)

    @torch.no_grad()
    def greedy(self, feats, lengths, max_tokens, goal=None):
        """Batched greedy decoding with a key/value cache; stops as soon as every sentence has ended.

        feats (R, M, F) are encoded once. lengths (R,): one sentence per row, translating its first
        lengths[r] latents; or (R, P): P sentences per row, e.g. all prefixes of a plan, which then share one
        encoder pass and one set of cross-attention keys/values.
        goal (k,) word ids, for the language reward, which only needs the first prefix of each plan that
        entails the goal: a sentence that has said the goal ends there, and so do the longer prefixes of its
        plan (their words are left unfinished: the reward never reads them).
        Returns word ids after BOS, (R, n) or (R, P, n), n <= max_tokens - 1, PAD after each EOS.
        """
        R, M, _ = feats.shape
        grid = lengths.view(R, -1)  # (R, P)
        memory_kv = self.memory_kv(self.encode(feats))  # per layer 2 x (R, H, M, d/H)
        mask = self.memory_mask(lengths, M)  # (R, 1, P, M)
        tokens = torch.full(grid.shape, BOS, dtype=torch.long, device=feats.device)  # (R, P)
        done = torch.zeros(grid.shape, dtype=torch.bool, device=feats.device)
        H, d = self.decoder[0].self_attn.heads, self.embed_token.embedding_dim
        buffer = (max_tokens - 1, *grid.shape, H, d // H)  # (N, R, P, H, d/H)
        caches = [{"k": feats.new_empty(buffer), "v": feats.new_empty(buffer)} for _ in self.decoder]
        out = torch.full((*grid.shape, max_tokens - 1), PAD, dtype=torch.long, device=feats.device)
        rows = torch.arange(R, device=feats.device)  # rows still being decoded
        for n in range(max_tokens - 1):
            x = self.embed_token(tokens) + self.token_pos[n]  # (r, P, d)
            for layer, kv, cache in zip(self.decoder, memory_kv, caches):
                x = layer.decode_step(x, cache, n, kv, mask)
            tokens = self.head(self.dec_norm(x)).argmax(-1).masked_fill(done, PAD)  # (r, P)
            out[rows, :, n] = tokens
            done = done | (tokens == EOS)
            if goal is not None and n + 1 >= len(goal):
                said = (out[rows, :, n + 1 - len(goal):n + 1] == goal).all(-1)  # (r, P) just said the goal
                done = done | (torch.cummax(said.long(), 1).values > 0)  # ... and every longer prefix
            going = ~done.all(1)  # (r,) rows with a sentence still being written
            if not bool(going.any()):
                break
            if int(going.sum()) < 0.75 * len(rows):  # drop finished rows, now and then: copying costs too
                rows, tokens, done, mask = rows[going], tokens[going], done[going], mask[going]
                memory_kv = [(k[going], v[going]) for k, v in memory_kv]
                for cache in caches:  # only the n+1 tokens written so far are worth copying
                    for key, full in cache.items():
                        cache[key] = full.new_empty((len(full), int(going.sum()), *full.shape[2:]))
                        cache[key][:n + 1] = full[:n + 1, going]
        out = out[..., :n + 1]  # (R, P, n)
        return out.squeeze(1) if lengths.dim() == 1 else out


# --- The world model: encoder, RSSM, decoder, reward and continue heads, translator ----------------------

class WorldModel(nn.Module):
    def __init__(self, obs_space, actions, vocab, cfg: Config):
        super().__init__()
        self.cfg, self.actions, self.vocab = cfg, actions, vocab
        cells = obs_space["image"].shape[0] * obs_space["image"].shape[1]
        self.feat_size = feat = cfg.deter + cfg.stoch * cfg.classes  # F, the size of s_hat = [h, z]
        self.encoder = GridEncoder(cells, cfg.hidden, cfg.hidden)
        self.rssm = RSSM(cfg.hidden, actions, cfg)
        self.decoder = GridDecoder(feat, cfg.hidden, cells)
        self.reward = TwoHotHead(feat, cfg.hidden)  # exists, but the reward-free BabyAI run never trains it
        self.cont = mlp(feat, cfg.hidden, 1, layers=2)  # logit of "not terminal", likewise unused here
        self.translator = Translator(feat, len(vocab), cfg)

    def observe(self, batch):
        """Posterior pass over a replayed chunk: feat (B, T, F), h (B, T, D), posterior logits (B, T, S, K)."""
        embed = self.encoder(batch["obs"])  # (B, T, E)
        action = F.one_hot(batch["action"], self.actions).float()  # (B, T, A)
        h, z, post = self.rssm.observe(embed, action, batch["is_first"])
        return torch.cat([h, z], -1), h, post  # feat = concat(h, flatten(z))


# =========================================================================================================
# 4. Replay buffer and translation windows (Algorithm 1, lines 7, 10 and 14)
# =========================================================================================================

class Replay:
    """Flat arrays of steps in arrival order, filled whole episodes at a time. Step t stores x_t (``image``,
    ``direction``), ``action`` a_{t-1} (the action that led to x_t, 0 at an episode start), ``reward`` r_t
    (received on arriving in x_t), ``is_terminal`` (x_t ends the episode; a time-out does not), ``is_first``
    and the narrator state s_t (line 7). The arrays double when full, so adding an episode during online
    training costs its own length, not a copy of the whole buffer."""

    def __init__(self):
        self.data, self.size = {}, 0

    def add_episode(self, episode: dict):
        n = len(episode["is_first"])
        for key, value in episode.items():
            value, buf = np.asarray(value), self.data.get(key)
            if buf is None or len(buf) < self.size + n:
                grown = np.empty((max(2 * (self.size + n), 1024),) + value.shape[1:], value.dtype)
                if buf is not None:
                    grown[:self.size] = buf[:self.size]
                self.data[key] = buf = grown
            buf[self.size:self.size + n] = value
        self.size += n

    @property
    def flat(self):
        return {k: v[:self.size] for k, v in self.data.items()}  # views, no copy

    def __len__(self):
        return self.size

    def sample(self, batch, length, rng):
        """Uniform chunks (B, T); the first step of every chunk is marked is_first (DreamerV3)."""
        starts = rng.integers(0, len(self) - length + 1, size=batch)  # (B,)
        idx = starts[:, None] + np.arange(length)  # (B, T)
        out = {k: v[idx] for k, v in self.flat.items()}
        out["is_first"] = out["is_first"].copy()
        out["is_first"][:, 0] = True
        return out


def cut_windows(is_first, max_len, rng):
    """Cut each row of a chunk into consecutive windows of random length 1..max_len that never cross an
    episode start. is_first (B, T) bool -> int array (W, 3) of (row, start, length)."""
    B, T = is_first.shape
    windows = []
    for b in range(B):
        bounds = list(np.flatnonzero(is_first[b])) + [T]  # segment starts; row 0 is always a start
        if bounds[0] != 0:
            bounds.insert(0, 0)
        for seg_start, seg_end in zip(bounds[:-1], bounds[1:]):
            t = seg_start
            while t < seg_end:
                length = min(int(rng.integers(1, max_len + 1)), seg_end - t)
                windows.append((b, t, length))
                t += length
    return np.array(windows, dtype=np.int64).reshape(-1, 3)


def gather_windows(feat, windows, max_len):
    """feat (B, T, F), windows (W, 3) -> padded window features (W, M, F) and lengths (W,)."""
    B, T, _ = feat.shape
    rows, starts, lengths = (torch.as_tensor(windows[:, i], device=feat.device) for i in range(3))
    offsets = torch.arange(max_len, device=feat.device)  # (M,)
    pos = (starts.unsqueeze(1) + offsets).clamp(max=T - 1)  # (W, M); padding repeats the last step
    return feat[rows.unsqueeze(1), pos], lengths  # (W, M, F), (W,)


def narrate_windows(narrate, vocab, states, windows, max_tokens):
    """True states of each window -> padded token ids (W, N). Sentences longer than N are cut."""
    ids = [vocab.encode(narrate(states[b, s:s + n]))[:max_tokens] for b, s, n in windows]
    out = np.full((len(ids), max(map(len, ids))), PAD, dtype=np.int64)
    for i, seq in enumerate(ids):
        out[i, :len(seq)] = seq
    return out  # (W, N)


# =========================================================================================================
# 5. World-model + translator training (Algorithm 1, lines 9-20)
# =========================================================================================================

def to_torch(batch, device):
    return {"obs": {k: torch.as_tensor(batch[k], device=device) for k in ("image", "direction")},
            **{k: torch.as_tensor(batch[k], device=device)
               for k in ("action", "is_first", "reward", "is_terminal") if k in batch}}


def world_model_loss(wm: WorldModel, batch, windows, tokens):
    """L_model = beta_pred L_pred + beta_dyn L_dyn + beta_rep L_rep + beta_trans L_trans (line 20).

    batch: a replayed chunk as tensors; windows (W, 3) cut from it; tokens (W, N) the narrations.
    L_pred holds the reward and continue heads where the env gives a reward (the teleporter); BabyAI's
    exploration is reward- and termination-free (Section 6.1.2), so there they stay untrained.
    Also returns the posterior feats (B, T, F), detached: the actor-critic's start states.
    """
    cfg = wm.cfg
    feat, h, post = wm.observe(batch)  # (B, T, F), (B, T, D), (B, T, S, K)        lines 11, 13
    prior = wm.rssm.prior(h)  # (B, T, S, K)
    dyn, rep = kl_losses(post, prior, cfg.free_bits)  # line 12
    pred = wm.decoder.nll(feat, batch["obs"]).mean()
    if cfg.env != "babyai":
        pred = pred + wm.reward.loss(feat, batch["reward"].float()).mean() + F.binary_cross_entropy_with_logits(
            wm.cont(feat).squeeze(-1), 1.0 - batch["is_terminal"].float())  # time-outs are not terminal
    # Translation (lines 14-19): option (a) lets the loss shape the latents, option (b) detaches them
    src = feat.detach() if cfg.detach_translator else feat
    window_feats, lengths = gather_windows(src, windows, cfg.window)  # (W, M, F), (W,)
    trans = wm.translator.loss(window_feats, lengths, tokens)
    loss = cfg.beta_pred * pred + cfg.beta_dyn * dyn + cfg.beta_rep * rep + cfg.beta_trans * trans
    return loss, {"loss/pred": pred, "loss/dyn": dyn, "loss/rep": rep, "loss/trans": trans}, feat.detach()


def train_step(wm, opt, replay, narrate, cfg: Config, rng):
    """One world-model + translator update on a replayed batch; returns metrics, the gradient norm and the
    batch's posterior feats (B, T, F) with its is_terminal flags (B, T)."""
    chunk = replay.sample(cfg.batch, cfg.seq_len, rng)  # line 10
    windows = cut_windows(chunk["is_first"], cfg.window, rng)  # line 14
    if len(windows) > cfg.trans_windows:  # a random subset: the translator's cost grows with W
        windows = windows[rng.choice(len(windows), cfg.trans_windows, replace=False)]
    tokens = torch.as_tensor(narrate_windows(narrate, wm.vocab, chunk["narrator_state"], windows,
                                             cfg.max_tokens), device=cfg.device)  # line 15
    batch = to_torch(chunk, cfg.device)
    loss, metrics, feat = world_model_loss(wm, batch, windows, tokens)  # lines 11-19
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = nn.utils.clip_grad_norm_(wm.parameters(), 1000.0)
    opt.step()  # line 20
    return metrics, grad_norm, feat, batch["is_terminal"]


def train_world_model(wm, replay, narrate, cfg: Config, rng, log_path=None):
    """Algorithm 1, lines 9-21, on a fixed replay (the reward-free exploration phase of Section 6.1.2)."""
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.wm_lr, eps=1e-8)
    history, log = [], open(log_path, "w") if log_path else None
    start = time.time()
    bar = tqdm(range(1, cfg.updates + 1), desc="world model", unit="upd", dynamic_ncols=True)
    for update in bar:
        metrics, grad_norm, _, _ = train_step(wm, opt, replay, narrate, cfg, rng)
        if update % cfg.log_every == 0 or update == cfg.updates:
            row = {"update": update, **{k: round(float(v.detach()), 4) for k, v in metrics.items()},
                   "grad_norm": round(float(grad_norm), 2), "time_s": round(time.time() - start, 1)}
            history.append(row)
            bar.set_postfix(pred=row["loss/pred"], trans=row["loss/trans"], dyn=row["loss/dyn"])
            if log:
                log.write(json.dumps(row) + "\n")
                log.flush()
    if log:
        log.close()
    return history


def plot_losses(history, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys = [k for k in history[0] if k.startswith("loss/")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3))
    x = [row["update"] for row in history]
    for ax, key in zip(axes, keys):
        ax.plot(x, [row[key] for row in history])
        ax.set_title(key), ax.set_xlabel("world-model update")
        if key == "loss/trans":
            ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# =========================================================================================================
# 6. Language goal -> reward, and a policy learnt inside the frozen world model (Section 5, Algorithm 2)
# =========================================================================================================

class PosteriorFilter:
    """The posterior state (h_t, z_t) of a real episode, updated one observation at a time (Alg. 1 lines 4-5)."""

    def __init__(self, wm):
        self.wm = wm

    def _update(self, obs, action, is_first):
        wm, device = self.wm, self.wm.cfg.device
        x = {k: torch.as_tensor(np.asarray(obs[k]), device=device)[None, None] for k in ("image", "direction")}
        embed = wm.encoder(x)[:, 0]  # (1, E)
        a = F.one_hot(torch.tensor([action], device=device), wm.actions).float()  # (1, A)
        self.h, self.z, self.post = wm.rssm.observe_step(self.h, self.z, a, embed,
                                                         torch.tensor([is_first], device=device))

    @torch.no_grad()
    def reset(self, obs):
        rssm = self.wm.rssm
        self.h = torch.zeros(1, rssm.D, device=self.wm.cfg.device)
        self.z = torch.zeros(1, rssm.S * rssm.K, device=self.wm.cfg.device)
        self._update(obs, 0, True)
        return self

    @torch.no_grad()
    def step(self, obs, action):
        self._update(obs, action, False)

    @property
    def feat(self):
        return torch.cat([self.h, self.z], -1)  # (1, F)


def start_state(wm, obs, batch):
    """Posterior of the (fixed) start state: h_0 (B, D) and B samples z_0 (B, S*K) (Alg. 2 input s_hat_0)."""
    f = PosteriorFilter(wm).reset(obs)
    return f.h.expand(batch, -1), wm.rssm.sample(f.post.expand(batch, -1, -1))


@torch.no_grad()
def imagine(wm, actor, h, z, horizon, greedy=False):
    """Algorithm 2 line 3, model_rollout: H steps of the policy in the prior.

    Returns feats (B, H+1, F) of s_hat_0..s_hat_H and actions (B, H); a_t leads from s_hat_t to s_hat_{t+1}.
    """
    feats, actions = [torch.cat([h, z], -1)], []
    for _ in range(horizon):
        a = actor.greedy(feats[-1]) if greedy else actor.sample(feats[-1])  # (B,)
        h = wm.rssm.step(h, z, F.one_hot(a, wm.actions).float())  # (B, D)
        z = wm.rssm.sample(wm.rssm.prior(h))  # (B, S*K)
        feats.append(torch.cat([h, z], -1)), actions.append(a)
    return torch.stack(feats, 1), torch.stack(actions, 1)


def entails(ids, goal_ids):
    """The paper's entailment: the goal is a substring of the translation (here: of its word ids).
    ids (W, n), goal_ids (k,) -> (W,) bool."""
    k = len(goal_ids)
    if ids.shape[1] < k:
        return torch.zeros(len(ids), dtype=torch.bool, device=ids.device)
    return (ids.unfold(1, k, 1) == goal_ids.to(ids.device)).all(-1).any(-1)


def first_hit_reward(hit):
    """Section 5.1: reward 1 at the first s_t whose prefix translation entails the goal, continues 0 from there.

    hit (B, H+1) bool: f_trans(s_hat_{0:t+1}) entails the goal.
        t          0    1    2    3    4
        hit        0    0    1    1    0      (later prefixes still hold the goal phrase, or not: ignored)
        reward     0    0    1    0    0
        cont       1    1    0    0    0      s_2 is terminal: nothing after it earns or costs anything
    Returns reward, cont (B, H+1) float.
    """
    reached = torch.cumsum(hit.long(), 1) > 0  # (B, H+1)
    before = F.pad(reached[:, :-1], (1, 0))  # reached at an earlier step
    return (reached & ~before).float(), (~reached).float()


def translation_reward(wm, feats, goal_ids):
    """All B x H prefixes s_hat_{0:t+1}, t = 1..H, translated in one batched greedy call (Alg. 2 lines 5-13)."""
    B, L, _ = feats.shape
    lengths = torch.arange(2, L + 1, device=feats.device).expand(B, L - 1)  # (B, H): prefix lengths 2..H+1
    ids = wm.translator.greedy(feats, lengths, wm.cfg.max_tokens, goal=goal_ids)  # (B, H, n)
    hit = entails(ids.flatten(0, 1), goal_ids).view(B, L - 1)  # (B, H)
    hit = F.pad(hit, (1, 0))  # (B, H+1): s_hat_0 alone is the start state, never rewarded
    return first_hit_reward(hit)


def naive_reward(wm, feats, goal_ids):
    """The paper's naive language reward: translate the whole plan, reward 1 at its last state if it entails
    the goal; no termination."""
    B, L, _ = feats.shape
    hit = entails(wm.translator.greedy(feats, torch.full((B,), L, device=feats.device), wm.cfg.max_tokens),
                  goal_ids)  # (B,)
    reward = torch.zeros(B, L, device=feats.device)
    reward[:, -1] = hit.float()
    return reward, torch.ones_like(reward)


@torch.no_grad()
def posterior_features(wm, flat, chunk=650):
    """Posterior feats (N, F) of every stored step of a flat replay, filtered in chunks (is_first resets)."""
    n = len(flat["is_first"])
    out = []
    for i in range(0, n, chunk * 32):
        part = {k: v[i:i + chunk * 32] for k, v in flat.items()}
        m = len(part["is_first"])
        pad = -m % chunk
        part = {k: np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for k, v in part.items()}
        batch = {k: v.reshape(-1, chunk, *v.shape[1:]) for k, v in part.items()}
        batch["is_first"] = batch["is_first"].copy()
        batch["is_first"][:, 0] = True
        feat, _, _ = wm.observe(to_torch(batch, wm.cfg.device))
        out.append(feat.flatten(0, 1)[:m])
    return torch.cat(out)  # (N, F)


def train_extrinsic_reward(wm, flat, goal_obj, cfg, rng, updates=2000, batch=1024):
    """The paper's 'extrinsic' baseline: label the exploration data with the true goal test and train a
    reward head on the frozen latents. The reward of arriving in s_t is whether s_t satisfies the goal."""
    feats = posterior_features(wm, flat)  # (N, F)
    labels = torch.as_tensor(envs.babyai_goal_reached(flat["narrator_state"], *goal_obj), dtype=torch.float32,
                             device=cfg.device)  # (N,)
    head = TwoHotHead(feats.shape[1], cfg.hidden).to(cfg.device)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    for _ in range(updates):
        idx = torch.as_tensor(rng.integers(0, len(feats), batch), device=cfg.device)
        loss = head.loss(feats[idx], labels[idx]).mean()
        opt.zero_grad(), loss.backward(), opt.step()
    return head.requires_grad_(False), float(labels.mean())


class ReturnScale:
    """DreamerV3's return normalisation: EMAs (rate 0.01) of the 5th and 95th percentile of the lambda-returns;
    advantages are divided by max(1, P95 - P05), so small returns are not blown up."""

    def __init__(self, rate=0.01):
        self.rate, self.low, self.high = rate, 0.0, 0.0

    def update(self, returns):
        low, high = torch.quantile(returns.detach().flatten().float(),
                                   torch.tensor([0.05, 0.95], device=returns.device)).tolist()
        self.low += self.rate * (low - self.low)
        self.high += self.rate * (high - self.high)
        return max(1.0, self.high - self.low)


class ActorCritic(nn.Module):
    """DreamerV3's actor-critic: REINFORCE on normalised lambda-return advantages with an entropy bonus, and a
    two-hot critic regularised towards its slow EMA copy."""

    def __init__(self, feat, actions, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.actor = Actor(feat, actions, cfg.hidden)
        self.critic = TwoHotHead(feat, cfg.hidden)
        self.slow_critic = TwoHotHead(feat, cfg.hidden).requires_grad_(False)
        self.slow_critic.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=1e-5)
        self.scale = ReturnScale()

    def update(self, feats, actions, reward, cont):
        """feats (B, H+1, F) and actions (B, H) from imagination; reward, cont (B, H+1) indexed by state.

        Weights: s_t counts with prod_{k=1..t} gamma * c_k, so s_0 counts fully, and a terminal state and
        everything after it not at all:
            t          0    1    2    3
            cont       1    1    0    0
            weight     1    g    0    0
        """
        cfg = self.cfg
        value_logits = self.critic(feats)  # (B, H+1, 255): one critic pass serves the returns and its loss
        with torch.no_grad():
            value = two_hot_decode(value_logits)  # (B, H+1)
            slow = self.slow_critic.predict(feats)  # (B, H+1)
            ret = lambda_return(reward, cont, value, cfg.lam, cfg.gamma)  # (B, H)
            weight = torch.cumprod(cfg.gamma * cont, 1) / cfg.gamma  # (B, H+1); cont_0 = 1
            weight = weight[:, :-1]  # (B, H)
            scale = self.scale.update(ret)
            adv = (ret - value[:, :-1]) / scale  # (B, H)
        logp = self.actor.log_probs(feats[:, :-1])  # (B, H, A)
        logp_a = logp.gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # (B, H)
        entropy = -(logp.exp() * logp).sum(-1)  # (B, H)
        actor_loss = -(weight * (logp_a * adv + cfg.entropy * entropy)).mean()
        bins = TWO_HOT_BINS.to(feats.device)
        targets = two_hot(ret, bins) + two_hot(slow[:, :-1], bins)  # the return, and the slow critic's value
        critic_loss = (weight * -(targets * value_logits[:, :-1].log_softmax(-1)).sum(-1)).mean()
        for opt, loss, net in ((self.actor_opt, actor_loss, self.actor), (self.critic_opt, critic_loss, self.critic)):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 100.0)
            opt.step()
        with torch.no_grad():
            for p, q in zip(self.critic.parameters(), self.slow_critic.parameters()):
                q.lerp_(p, 0.02)
        return {"actor_loss": actor_loss.item(), "critic_loss": critic_loss.item(),
                "entropy": entropy.mean().item(), "return_scale": scale}


def task_actor_critic(wm, ac, feat, is_terminal, horizon):
    """The actor-critic step of online DreamerV3 training (the teleporter): imagine ``horizon`` steps from
    every posterior state of the replayed batch, on the learned reward and continue heads.

    feat (B, T, F) posterior feats of the world model's batch (detached), is_terminal (B, T).
    """
    D = wm.rssm.D
    start = feat.flatten(0, 1)  # (B*T, F)
    feats, actions = imagine(wm, ac.actor, start[:, :D], start[:, D:], horizon)  # (B*T, H+1, F), (B*T, H)
    with torch.no_grad():
        reward = wm.reward.predict(feats)  # (B*T, H+1)
        cont = torch.sigmoid(wm.cont(feats)).squeeze(-1)  # (B*T, H+1): the predicted P(not terminal)
        cont[:, 0] = 1.0 - is_terminal.flatten().float()  # a real terminal start leads nowhere
    return ac.update(feats, actions, reward, cont)


# =========================================================================================================
# 7. Evaluators: translations vs the narration of what truly happened; real-environment success
# =========================================================================================================

BLEU4 = BLEU(smooth_method="none", effective_order=False)  # uniform weights, no smoothing, brevity penalty


def sentence_bleu4(hypothesis, reference):
    """Sentence BLEU-4 as the paper scores it (sacrebleu), in [0, 1]; under 4 words scores 0."""
    return BLEU4.sentence_score(hypothesis, [reference]).score / 100.0


def sample_windows(episode_lengths, count, max_len, rng):
    """Random (episode, start, length) windows, lengths 1..max_len, each inside one episode."""
    ep = rng.integers(0, len(episode_lengths), size=count)
    lengths = np.minimum(rng.integers(1, max_len + 1, size=count), episode_lengths[ep])
    starts = (rng.random(count) * (episode_lengths[ep] - lengths + 1)).astype(np.int64)
    return np.stack([ep, starts, lengths], 1)  # (W, 3)


@torch.no_grad()
def evaluate_translation(wm, episodes, narrate, cfg: Config, rng, chunk=500):
    """Translate held-out windows from posterior latents and from prior latents imagined open-loop from the
    window's first posterior state with the window's real actions; compare with the narration.

    episodes: a dict of arrays (E, L, ...) of whole episodes from reset. Returns a report dict.
    """
    wm.eval()
    batch = to_torch(episodes, cfg.device)
    feat, h, _ = wm.observe(batch)  # (E, L, F)
    lengths_per_ep = np.full(len(episodes["is_first"]), episodes["is_first"].shape[1])
    windows = sample_windows(lengths_per_ep, cfg.eval_windows, cfg.window, rng)  # (W, 3)
    post_feats, lengths = gather_windows(feat, windows, cfg.window)  # (W, M, F)
    # Imagination: s_hat_0 is the posterior at the window start; a_{start+k} leads to step start+k
    D = cfg.deter
    start_feat = post_feats[:, 0]  # (W, F)
    pos = torch.as_tensor(windows[:, 1:2] + np.arange(1, cfg.window), device=cfg.device)  # (W, M-1)
    pos = pos.clamp(max=feat.shape[1] - 1)
    rows = torch.as_tensor(windows[:, :1], device=cfg.device)
    actions = F.one_hot(batch["action"][rows, pos], wm.actions).float()  # (W, M-1, A)
    hs, zs = wm.rssm.open_loop(start_feat[:, :D], start_feat[:, D:], actions)  # (W, M-1, D), (W, M-1, S*K)
    prior_feats = torch.cat([start_feat.unsqueeze(1), torch.cat([hs, zs], -1)], 1)  # (W, M, F)
    references = [narrate(episodes["narrator_state"][e, s:s + n]) for e, s, n in windows]
    report = {"windows": len(windows)}
    for name, feats in (("posterior", post_feats), ("prior", prior_feats)):
        hyps = [wm.vocab.decode(ids) for i in range(0, len(windows), chunk)
                for ids in wm.translator.greedy(feats[i:i + chunk], lengths[i:i + chunk], cfg.max_tokens).cpu()]
        exact = np.mean([hy == re for hy, re in zip(hyps, references)])
        bleu = np.mean([sentence_bleu4(hy, re) for hy, re in zip(hyps, references)])
        report[name] = {"exact_match": float(exact), "bleu4": float(bleu),
                        "examples": [{"narration": re, "translation": hy}
                                     for hy, re in list(zip(hyps, references))[:5]]}
    wm.train()
    return report


@torch.no_grad()
def evaluate_policy(env, wm, actor, goal_obj, horizon, episodes):
    """Real-environment success (Section 6.1.2): episodes of at most ``horizon`` steps with the policy's
    sampled actions; success = facing the goal object at some step."""
    successes, f = 0, PosteriorFilter(wm)
    for _ in range(episodes):
        obs, info = env.reset()
        f.reset(obs)
        for _ in range(horizon):
            if envs.babyai_goal_reached(info["narrator_state"], *goal_obj):
                break
            action = int(actor.sample(f.feat))
            obs, _, _, _, info = env.step(action)
            f.step(obs, action)
        successes += bool(envs.babyai_goal_reached(info["narrator_state"], *goal_obj))
    return successes


@torch.no_grad()
def evaluate_plans(env, wm, actor, narrate, cfg: Config, plan_end, real_end=None, episodes=1):
    """Plan translation vs plan execution (supplementary Algorithm 1, research question 1).

    From the posterior of the current real state, imagine ``plan_len`` steps with the greedy actor and
    translate the plan (what the agent says before acting); execute the same actions open-loop in the real
    env and narrate the real states; score sentence BLEU-4; start the next plan from the new real state.
    As in the paper, this repeats "until either the episode actually terminates, or the world model predicts
    the episode terminates": ``plan_end(feats)`` is the step of the plan at which the model predicts the
    end (``plan_len`` if it does not), ``real_end(info)`` ends the real episode beyond the env's own flags
    (a BabyAI mission ends at its goal). A plan's score compares its translation (up to the predicted
    end) with the narration of its execution, as the paper does; ``bleu4_executed`` scores instead the
    translation of only the steps executed, which also counts a plan whose episode ended a step before
    the model expected as wrong.
    """
    plans, f = [], PosteriorFilter(wm)
    for _ in range(episodes):
        obs, info = env.reset()
        f.reset(obs)
        done = False
        while not done:
            feats, actions = imagine(wm, actor, f.h, f.z, cfg.plan_len, greedy=True)  # (1, P+1, F), (1, P)
            end = plan_end(feats)
            feats = feats[:, :end + 1]  # the plan, up to where the model predicts its episode ends
            said = wm.vocab.decode(wm.translator.greedy(feats, torch.tensor([end + 1]), cfg.max_tokens)[0])
            states = [info["narrator_state"]]
            for action in actions[0, :end].tolist():
                obs, _, terminated, truncated, info = env.step(action)
                f.step(obs, action)
                states.append(info["narrator_state"])
                done = terminated or truncated or bool(real_end and real_end(info))
                if done:
                    break
            done = done or end < cfg.plan_len
            n = len(states)
            scored = said if n == feats.shape[1] else wm.vocab.decode(
                wm.translator.greedy(feats[:, :n], torch.tensor([n]), cfg.max_tokens)[0])
            narration = narrate(np.array(states))
            plans.append({"steps": n - 1, "plan": said, "narration": narration,
                          "bleu4": sentence_bleu4(said, narration), "translation_executed": scored,
                          "bleu4_executed": sentence_bleu4(scored, narration)})
    return plans


def print_plans(plans, note=""):
    """What evaluate_plans found, one plan per two lines: what the agent said, then what happened."""
    print(f"the agent's plan, said before acting  ->  what then happened{' ' + note if note else ''}:")
    for p in plans:
        print(f"  [{p['steps']:2d} steps] {p['plan']}\n             -> {p['narration']}   (BLEU-4 {p['bleu4']:.2f})")


def teleport_tvd(sentences):
    """Per-teleporter total variation distance between where a batch of plan translations says each
    teleporter led and its true probabilities (supplementary Algorithm 2, research question 2).
    Returns {teleporter: TVD} for the teleporters the plans use; see tvd_of_readings."""
    return tvd_of_readings([narrators.read_teleports(s) for s in sentences])


def tvd_of_readings(readings):
    """readings: per sentence, its (teleporter, region) uses, or None where the sentence cannot be read.

    Every use of a teleporter is one sample; a sentence that cannot be read counts, for every teleporter,
    as one more outcome of its own, whose true probability is 0; so does a landing in a region the
    teleporter never leads to.
    """
    unreadable = sum(r is None for r in readings)
    uses = [use for r in readings if r for use in r]
    tvd = {}
    for name, (_, _, targets) in envs.TELEPORTERS.items():
        landed = [region for teleporter, region in uses if teleporter == name]
        if not landed:
            continue
        total = len(landed) + unreadable
        true = {narrators.REGION_OF[cell]: p for cell, p in targets}
        outcomes = set(landed) | set(true)
        tvd[name] = 0.5 * (sum(abs(landed.count(o) / total - true.get(o, 0.0)) for o in outcomes)
                           + unreadable / total)
    return tvd


def perfect_readings(readings, rng):
    """The same teleporter uses with every landing drawn from the true probabilities: what a perfect world
    model and translator would say. Its TVD is the floor that a finite number of plans leaves."""
    def draw(name):
        targets = envs.TELEPORTERS[name][2]
        return narrators.REGION_OF[targets[rng.choice(len(targets), p=[p for _, p in targets])][0]]
    return [[(name, draw(name)) for name, _ in r] for r in readings if r is not None]


def plan_lengths(wm, feats):
    """Latent states of each imagined plan up to and including the first that the continue head calls
    terminal (all of them if none): feats (n, P+1, F) -> (n,)."""
    terminal = torch.sigmoid(wm.cont(feats[:, 1:])).squeeze(-1) < 0.5  # (n, P)
    first = terminal.float().argmax(1) + 2  # (n,): s_0 .. the terminal state
    return torch.where(terminal.any(1), first, torch.full_like(first, feats.shape[1]))


@torch.no_grad()
def evaluate_tvd(env, wm, actor, cfg: Config, rng):
    """The stochastic evaluation (supplementary Algorithm 2) and the evaluation return, on the same episodes.

    From each start state of an episode, draw ``tvd_plans`` plans of ``plan_len`` steps with sampled
    latents and the policy's sampled actions, each cut where the model predicts its episode ends (what an
    imagined rollout holds after a terminal state was never trained on: the replay starts a new episode
    there), translate them, read back where each teleporter led; TVD per
    teleporter against the truth, averaged over the teleporters the plans use; then the agent moves on by
    executing its policy for ``plan_len`` steps. Averaged over all start states of ``tvd_episodes`` episodes.
    Also: the TVD of the counts pooled over all plans, and the floor of both for a perfect model.
    """
    n, f = cfg.tvd_plans, PosteriorFilter(wm)
    per_start, floor, readings_all, returns, examples = [], [], [], [], []
    for _ in range(cfg.tvd_episodes):
        obs, info = env.reset()
        f.reset(obs)
        done, ret = False, 0.0
        while not done:
            h, z = f.h.expand(n, -1), wm.rssm.sample(f.post.expand(n, -1, -1))  # (n, D), (n, S*K)
            feats, _ = imagine(wm, actor, h, z, cfg.plan_len)  # (n, P+1, F)
            ids = wm.translator.greedy(feats, plan_lengths(wm, feats), cfg.max_tokens)  # (n, N')
            sentences = [wm.vocab.decode(row) for row in ids]
            readings = [narrators.read_teleports(s) for s in sentences]
            tvd = tvd_of_readings(readings)
            if tvd:
                per_start.append(float(np.mean(list(tvd.values()))))
                floor.append(float(np.mean(list(tvd_of_readings(perfect_readings(readings, rng)).values()))))
                if len(examples) < 3:
                    examples.append({"tvd": tvd, "plans": sentences[:5]})
            readings_all += readings
            for _ in range(cfg.plan_len):
                action = int(actor.sample(f.feat))
                obs, reward, terminated, truncated, info = env.step(action)
                f.step(obs, action)
                ret, done = ret + reward, terminated or truncated
                if done:
                    break
        returns.append(ret)
    pooled = tvd_of_readings(readings_all)
    mean = lambda values: float(np.mean(list(values))) if len(values) else None  # None: no teleporter used
    return {"mean_tvd": mean(per_start), "floor_tvd": mean(floor), "pooled_tvd": mean(pooled.values()),
            "pooled_floor_tvd": mean(tvd_of_readings(perfect_readings(readings_all, rng)).values()),
            "pooled_per_teleporter": pooled, "start_states": len(per_start),
            "unreadable": sum(r is None for r in readings_all) / max(1, len(readings_all)),
            "return": float(np.mean(returns)), "success": float(np.mean([r > 0 for r in returns])),
            "examples": examples}


# =========================================================================================================
# 8. Exploration, checkpoints, the two phases of Section 6.1.2, online training (Algorithm 1), main()
# =========================================================================================================

def start_episode(obs, info):
    """A new episode record: lists of the replay's keys, holding x_0."""
    return {"image": [obs["image"]], "direction": [obs["direction"]], "action": [0], "reward": [0.0],
            "is_terminal": [False], "is_first": [True], "narrator_state": [info["narrator_state"]]}


def record_step(ep, obs, action, reward, terminated, info):
    for key, value in (("image", obs["image"]), ("direction", obs["direction"]), ("action", action),
                       ("reward", reward), ("is_terminal", terminated), ("is_first", False),
                       ("narrator_state", info["narrator_state"])):
        ep[key].append(value)


def finish_episode(ep):
    return {k: np.asarray(v) for k, v in ep.items()}


def explore(env, steps, rng, desc="explore"):
    """Uniform-random exploration in whole episodes (the env ends them), as a list of episode dicts."""
    episodes, total = [], 0
    with tqdm(total=steps, desc=desc, unit="step", dynamic_ncols=True) as bar:
        while total < steps:
            obs, info = env.reset()
            ep, done = start_episode(obs, info), False
            while not done and total < steps:
                action = int(rng.integers(env.action_space.n))
                obs, reward, terminated, truncated, info = env.step(action)
                record_step(ep, obs, action, reward, terminated, info)
                done, total = terminated or truncated, total + 1
                bar.update(1)
            episodes.append(finish_episode(ep))
    return episodes


def stack_episodes(episodes):
    """Equal-length episodes -> dict of arrays (E, L, ...)."""
    return {k: np.stack([ep[k] for ep in episodes]) for k in episodes[0]}


def world_model_settings(cfg: Config, keys=WORLD_MODEL_KEYS) -> dict:
    return {k: getattr(cfg, k) for k in keys}


class CheckpointMismatch(Exception):
    pass


NARRATORS = {"babyai": (narrators.narrate_babyai, narrators.BABYAI_VOCAB),
             "teleport": (narrators.narrate_teleport, narrators.TELEPORT_VOCAB)}


def make_world_model(env, cfg: Config):
    vocab = NARRATORS[cfg.env][1]
    return WorldModel(env.observation_space, env.action_space.n, vocab, cfg).to(cfg.device)


def load_world_model(path, cfg: Config, env, adopt=False, keys=WORLD_MODEL_KEYS):
    """Load a saved world model. A checkpoint trained with other settings (``keys``) is refused, unless
    ``adopt`` (an explicitly named checkpoint): then its settings replace cfg's, and only another environment
    or layout is refused. Returns the model, the checkpoint and the config in force."""
    try:
        ckpt = torch.load(path, map_location=cfg.device, weights_only=False)
        saved = ckpt["settings"]
    except Exception as e:  # not a checkpoint of ours: say so instead of a traceback
        raise CheckpointMismatch(f"{path} is not a Somniloquy checkpoint ({type(e).__name__})") from None
    keys = ("env", "layout_seed") if adopt else keys
    diff = [f"--{k.replace('_', '-')} {saved.get(k)!r} (asked {getattr(cfg, k)!r})" for k in keys
            if saved.get(k) != getattr(cfg, k)]
    if diff:
        raise CheckpointMismatch(f"{path} was trained with other settings: " + ", ".join(diff)
                                 + ("" if adopt else ". Pass --retrain to replace it or --run-dir to keep both."))
    cfg = dataclasses.replace(cfg, **saved)
    wm = make_world_model(env, cfg)
    wm.load_state_dict(ckpt["state_dict"])
    return wm, ckpt, cfg


def save_atomic(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def world_model_phase(cfg: Config, env, narrate, run_dir, rng):
    """Section 6.1.2, first half: explore reward-free, train world model + translator, save, report."""
    ckpt_path = os.path.join(run_dir, "world_model.pt")
    if cfg.world_model or (os.path.exists(ckpt_path) and not cfg.retrain):
        path = cfg.world_model or ckpt_path
        wm, ckpt, cfg = load_world_model(path, cfg, env, adopt=bool(cfg.world_model))
        print(f"reusing the world model in {path}" + ("" if cfg.world_model else " (pass --retrain to train a new one)"))
    else:
        os.makedirs(run_dir, exist_ok=True)
        path = ckpt_path
        t0 = time.time()
        replay = Replay()
        for ep in explore(env, cfg.explore_steps, rng):
            replay.add_episode(ep)
        np.savez_compressed(os.path.join(run_dir, "replay.npz"), **replay.flat)  # for the extrinsic baseline
        explore_s = time.time() - t0
        wm = make_world_model(env, cfg)
        t1 = time.time()
        history = train_world_model(wm, replay, narrate, cfg, rng, os.path.join(run_dir, "wm_metrics.jsonl"))
        train_s = time.time() - t1
        plot_losses(history, os.path.join(run_dir, "wm_losses.png"))
        ckpt = {"settings": world_model_settings(cfg), "state_dict": wm.state_dict(), "vocab": wm.vocab.words,
                "timing": {"explore_s": round(explore_s, 1), "train_s": round(train_s, 1),
                           "updates_per_s": round(cfg.updates / train_s, 2)}}
        save_atomic(ckpt, path)  # saved before the evaluation, which a later run can redo
        print(f"saved {path}; exploration {explore_s:.0f} s, training {train_s:.0f} s")
    if "report" not in ckpt:
        heldout_rng = np.random.default_rng(cfg.seed + 10_000)  # other actions than the training data
        heldout = stack_episodes([ep for ep in explore(env, 64 * 64, heldout_rng, desc="held-out")
                                  if len(ep["is_first"]) == env.max_steps + 1])
        ckpt["report"] = {**evaluate_translation(wm, heldout, narrate, cfg, heldout_rng), **ckpt["timing"]}
        save_atomic(ckpt, path)
        with open(os.path.join(os.path.dirname(path), "wm_report.json"), "w") as f:
            json.dump(ckpt["report"], f, indent=2)
    report = ckpt["report"]
    for name in ("posterior", "prior"):
        for ex in report[name]["examples"][:2]:
            print(f"  [{name}] narration:   {ex['narration']}\n  [{name}] translation: {ex['translation']}")
    for name, what in (("posterior", "posterior latents"), ("prior", "imagined latents (open loop)")):
        r = report[name]
        print(f"translation exact match {100 * r['exact_match']:.1f}%, BLEU-4 {r['bleu4']:.2f} "
              f"on {report['windows']} held-out windows, {what}")
    return wm.eval().requires_grad_(False), cfg, path


def policy_phase(wm, cfg: Config, env, narrate, goal_obj, wm_path, rng):
    """Section 6.1.2, second half (Algorithm 2): a fresh actor-critic for one goal, trained only inside the
    frozen world model, evaluated in the real environment every ``eval_every`` updates."""
    out_dir = os.path.join(os.path.dirname(wm_path), f"policy-{cfg.goal.replace(' ', '_')}-{cfg.reward}")
    os.makedirs(out_dir, exist_ok=True)
    goal_ids = torch.tensor(wm.vocab.encode(cfg.goal)[1:-1], device=cfg.device)
    if cfg.reward == "extrinsic":
        replay_path = os.path.join(os.path.dirname(wm_path), "replay.npz")
        head, rate = train_extrinsic_reward(wm, dict(np.load(replay_path)), goal_obj, cfg, rng)
        print(f"extrinsic reward head trained on {replay_path} (goal test true on {100 * rate:.2f}% of steps)")
    ac = ActorCritic(wm.feat_size, wm.actions, cfg).to(cfg.device)
    obs0, _ = env.reset()
    history, start = [], time.time()
    log = open(os.path.join(out_dir, "policy_metrics.jsonl"), "w")
    bar = tqdm(range(1, cfg.policy_updates + 1), desc=f"policy ({cfg.reward})", unit="upd", dynamic_ncols=True)
    for update in bar:
        h, z = start_state(wm, obs0, cfg.imag_batch)
        feats, actions = imagine(wm, ac.actor, h, z, cfg.horizon)  # (B, H+1, F), (B, H)
        if cfg.reward == "translation":
            reward, cont = translation_reward(wm, feats, goal_ids)
        elif cfg.reward == "naive":
            reward, cont = naive_reward(wm, feats, goal_ids)
        else:
            with torch.no_grad():
                reward = head.predict(feats)  # (B, H+1)
            reward[:, 0], cont = 0.0, torch.ones_like(reward)
        modelled = float(((reward > 0.5).any(1)).float().mean())  # the paper's modelled success (Figure 4)
        row = {"update": update, "modelled_success": round(modelled, 4),
               **{k: round(v, 5) for k, v in ac.update(feats, actions, reward, cont).items()}}
        if update % cfg.eval_every == 0 or update == cfg.policy_updates:
            row["real_success"] = evaluate_policy(env, wm, ac.actor, goal_obj, cfg.horizon, cfg.eval_episodes)
            bar.set_postfix(modelled=row["modelled_success"], real=f"{row['real_success']}/{cfg.eval_episodes}")
        row["time_s"] = round(time.time() - start, 1)
        history.append(row)
        log.write(json.dumps(row) + "\n")
    log.close()
    plot_success(history, cfg, os.path.join(out_dir, "success.png"))
    # The model predicts the end where the language reward does: at the first prefix that says the goal.
    plans = evaluate_plans(env, wm, ac.actor, narrate, cfg,
                           plan_end=lambda feats: min(cfg.plan_len, int(translation_reward(wm, feats, goal_ids)[1].sum())),
                           real_end=lambda info: envs.babyai_goal_reached(info["narrator_state"], *goal_obj))
    real = history[-1]["real_success"]
    report = {"goal": cfg.goal, "reward": cfg.reward, "real_success": real, "episodes": cfg.eval_episodes,
              "first_full_success_update": next((r["update"] for r in history
                                                 if r.get("real_success") == cfg.eval_episodes), None),
              "plan_bleu4": float(np.mean([p["bleu4"] for p in plans])),
              "plan_bleu4_executed": float(np.mean([p["bleu4_executed"] for p in plans])), "plans": plans,
              "policy_s": round(time.time() - start, 1)}
    torch.save({"settings": dataclasses.asdict(cfg), "actor": ac.actor.state_dict(),
                "critic": ac.critic.state_dict()}, os.path.join(out_dir, "policy.pt"))
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    print_plans(plans)
    print(f"plan-translation BLEU-4 {report['plan_bleu4']:.2f} (of only the steps executed: "
          f"{report['plan_bleu4_executed']:.2f}); policy, metrics and success.png in {out_dir}")
    print(f"real success {real}/{cfg.eval_episodes}")
    return report


def plot_success(history, cfg: Config, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot([r["update"] for r in history], [r["modelled_success"] for r in history], label="modelled")
    evals = [r for r in history if "real_success" in r]
    ax.plot([r["update"] for r in evals], [r["real_success"] / cfg.eval_episodes for r in evals], "o-",
            label="real")
    ax.set_xlabel("policy update"), ax.set_ylabel("success rate"), ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{cfg.goal} ({cfg.reward})"), ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- Online training on the stochastic teleporter (Algorithm 1 with acting; research questions 2, 3) ---------

def plan_end_from_cont(wm):
    """Where the world model predicts that a plan's episode ends: the steps up to the first state its
    continue head calls terminal, else the whole plan."""
    return lambda feats: int(plan_lengths(wm, feats)[0]) - 1


def online_phase(cfg: Config, env, run_dir, rng):
    """DreamerV3's online loop with Somniloquy's translator (Algorithm 1): a random prefill, then act with the
    current policy, store transitions and narrator states, and every ``train_every`` env steps update the
    world model + translator (lines 9-20) and the actor-critic in imagination from the batch's posterior
    states. Every ``tvd_every`` env steps, the stochastic evaluation and the evaluation return."""
    ckpt_path = os.path.join(run_dir, "somniloquy.pt")
    if cfg.world_model or (os.path.exists(ckpt_path) and not cfg.retrain):
        path = cfg.world_model or ckpt_path
        wm, ckpt, cfg = load_world_model(path, cfg, env, adopt=bool(cfg.world_model), keys=ONLINE_KEYS)
        ac = ActorCritic(wm.feat_size, wm.actions, cfg).to(cfg.device)
        ac.actor.load_state_dict(ckpt["actor"])
        print(f"reusing the trained run in {path}" + ("" if cfg.world_model else " (pass --retrain to train anew)"))
        return final_report(cfg, env, wm.eval().requires_grad_(False), ac.actor, os.path.dirname(path), rng)
    os.makedirs(run_dir, exist_ok=True)
    narrate = NARRATORS[cfg.env][0]
    wm = make_world_model(env, cfg)
    ac = ActorCritic(wm.feat_size, wm.actions, cfg).to(cfg.device)
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.wm_lr, eps=1e-8)
    replay = Replay()
    for ep in explore(env, cfg.prefill, rng, desc="prefill"):
        replay.add_episode(ep)
    log = open(os.path.join(run_dir, "metrics.jsonl"), "w")
    history, returns, updates, start = [], [], 0, time.time()
    f = PosteriorFilter(wm)
    obs, info = env.reset()
    f.reset(obs)
    ep, ep_return = start_episode(obs, info), 0.0
    bar = tqdm(total=cfg.env_steps, initial=cfg.prefill, desc="online", unit="step", dynamic_ncols=True)
    for step in range(cfg.prefill + 1, cfg.env_steps + 1):
        with torch.no_grad():
            action = int(ac.actor.sample(f.feat))  # lines 4-6: act from the posterior of the real state
        obs, reward, terminated, truncated, info = env.step(action)
        record_step(ep, obs, action, reward, terminated, info)  # line 7
        f.step(obs, action)
        ep_return += reward
        if terminated or truncated:
            replay.add_episode(finish_episode(ep))
            returns.append(ep_return)
            obs, info = env.reset()
            f.reset(obs)
            ep, ep_return = start_episode(obs, info), 0.0
        bar.update(1)
        if step % cfg.train_every == 0:
            metrics, grad_norm, feat, is_terminal = train_step(wm, opt, replay, narrate, cfg, rng)
            ac_metrics = task_actor_critic(wm, ac, feat, is_terminal, cfg.ac_horizon)
            updates += 1
            if updates % cfg.log_every == 0:
                row = {"env_steps": step, "updates": updates,
                       **{k: round(float(v.detach()), 4) for k, v in metrics.items()},
                       **{k: round(v, 5) for k, v in ac_metrics.items()}, "grad_norm": round(float(grad_norm), 2),
                       "train_return": round(float(np.mean(returns[-20:])), 3) if returns else None,
                       "time_s": round(time.time() - start, 1)}
                log.write(json.dumps(row) + "\n"), log.flush()
        if step % cfg.tvd_every == 0 or step == cfg.env_steps:
            wm.eval()  # no translator dropout while evaluating
            result = evaluate_tvd(env, wm, ac.actor, cfg, rng)
            wm.train()
            row = {"env_steps": step, "updates": updates, "time_s": round(time.time() - start, 1), **result}
            history.append(row)
            log.write(json.dumps(row) + "\n"), log.flush()
            bar.set_postfix(tvd=row["mean_tvd"] and round(row["mean_tvd"], 3), ret=f"{row['return']:.2f}")
    bar.close(), log.close()
    plot_tvd(history, cfg, os.path.join(run_dir, "tvd.png"))
    ckpt = {"settings": world_model_settings(cfg, ONLINE_KEYS), "state_dict": wm.state_dict(),
            "vocab": wm.vocab.words, "actor": ac.actor.state_dict(), "critic": ac.critic.state_dict(),
            "history": history, "train_s": round(time.time() - start, 1)}
    save_atomic(ckpt, ckpt_path)
    print(f"saved {ckpt_path}; online training {ckpt['train_s']:.0f} s")
    return final_report(cfg, env, wm.eval().requires_grad_(False), ac.actor, run_dir, rng, history)


def final_report(cfg: Config, env, wm, actor, run_dir, rng, history=None):
    """The last TVD evaluation (rerun when a saved run is reused), the plan-translation BLEU-4, the summary."""
    final = history[-1] if history else evaluate_tvd(env, wm, actor, cfg, rng)
    plans = evaluate_plans(env, wm, actor, NARRATORS[cfg.env][0], cfg, plan_end=plan_end_from_cont(wm),
                           episodes=3)
    report = {**final, "plan_bleu4": float(np.mean([p["bleu4"] for p in plans])),
              "plan_bleu4_executed": float(np.mean([p["bleu4_executed"] for p in plans])), "plans": plans}
    with open(os.path.join(run_dir, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    print_plans(plans[:4], "(stochastic: they may differ)")
    print(f"plan-translation BLEU-4 {report['plan_bleu4']:.2f} (informative: outcomes are random); report.json, "
          f"metrics.jsonl and tvd.png in {run_dir}")
    if final["mean_tvd"] is None:
        print(f"final mean TVD: none (no plan used a teleporter), evaluation return {final['return']:.2f}")
    else:
        print(f"final mean TVD {final['mean_tvd']:.3f} (a perfect model with as many plans: "
              f"{final['floor_tvd']:.3f}; pooled over all plans {final['pooled_tvd']:.3f}), "
              f"evaluation return {final['return']:.2f}")
    return report


def plot_tvd(history, cfg: Config, path):
    """The paper's Figure 3 for one run: mean TVD and evaluation return vs env steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x = [r["env_steps"] for r in history]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3))
    for key, style, label in (("mean_tvd", "o-", "mean TVD (per start state)"),
                              ("pooled_tvd", "s-", "pooled over all plans"),
                              ("floor_tvd", "k--", "perfect model, same plans")):
        left.plot(x, [np.nan if r[key] is None else r[key] for r in history], style, label=label)
    left.set_xlabel("env steps"), left.set_ylabel("TVD"), left.set_ylim(0, 1), left.legend(fontsize=7)
    right.plot(x, [r["return"] for r in history], "o-")
    right.set_xlabel("env steps"), right.set_ylabel("evaluation return"), right.set_ylim(-0.05, 1.05)
    fig.suptitle(f"teleporter, translation gradients {'detached' if cfg.detach_translator else 'on'}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    cfg = parse_config(argv)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    env = envs.make_env(cfg.env, cfg.layout_seed)
    narrate = NARRATORS[cfg.env][0]
    goal_obj = None
    if cfg.goal:  # refuse a goal the narrator can never say before anything is trained or written
        offered = narrators.babyai_goals(env.objects())
        cfg = dataclasses.replace(cfg, goal=" ".join(cfg.goal.lower().split()))
        if cfg.goal not in offered:
            print(f"error: the narrator can never say {cfg.goal!r} in layout {cfg.layout_seed}; "
                  f"this layout offers: {', '.join(offered)}", file=sys.stderr)
            return 2
        goal_obj = narrators.parse_babyai_goal(cfg.goal)
    if cfg.world_model and not os.path.isfile(cfg.world_model):
        print(f"error: --world-model {cfg.world_model!r} is not a file", file=sys.stderr)
        return 2
    if cfg.env == "teleport":
        run_dir = cfg.run_dir or os.path.join("runs", f"teleport{'-detached' * cfg.detach_translator}-seed{cfg.seed}")
    else:
        run_dir = cfg.run_dir or os.path.join("runs", f"{cfg.env}-layout{cfg.layout_seed}")
    try:
        if cfg.env == "teleport":
            online_phase(cfg, env, run_dir, rng)
            return 0
        wm, cfg, wm_path = world_model_phase(cfg, env, narrate, run_dir, rng)
    except CheckpointMismatch as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if goal_obj is not None:
        policy_phase(wm, cfg, env, narrate, goal_obj, wm_path, rng)
    return 0


if __name__ == "__main__":
    sys.exit(main())
