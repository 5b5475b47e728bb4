"""Somniloquy in one file: a DreamerV3 world model that learns to say, in words, what its latent plans mean.

Paper: "Translating Latent State World Model Representations into Natural Language" (Somniloquy).
A transformer *translator* f_trans reads a sequence of RSSM latent states s_hat_{0:M} and writes the sentence
a rule-based narrator would say about the true states behind them (Section 4, Algorithm 1). It is trained in
the same update as the world model, and its loss may shape the latents (option (a), the default) or not
(option (b), ``--detach-translator``). The same translator turns a language goal into a reward: a latent
state is rewarded when the translation of the plan up to it first contains the goal (Section 5), so a policy
can be trained inside the frozen world model with no reward from the environment (Algorithm 2). Online
environments train the whole agent on their task reward (Algorithm 1 with acting) and score what the
translations of the agent's plans say against what really happens (research questions 1-3).

Run:
    python somniloquy.py --env babyai                               # 50K random steps -> world model
    python somniloquy.py --env babyai --goal "go to the blue ball"  # ... then a policy for the goal
    python somniloquy.py --env teleport                             # online training, TVD of sampled plans
    python somniloquy.py --env crafter                              # online on pixels, plans vs their execution
    python somniloquy.py --env thor --thor-executable PATH          # the same in AI2THOR's kitchen (needs a build)
A run killed part-way goes on from its last checkpoint when started again with the same command.

Shape letters in comments (one meaning each):
    B batch of sequences   T steps of a replayed chunk   L steps of an imagined rollout   A actions
    S stochastic groups    K classes per group   D deter (size of h)   F feat = D + S*K   E embedding
    C components of the optional mixture prior (--prior-components)
    W translation windows  M latent steps of a window   N tokens of a sentence   V vocabulary
    d translator width     nh attention heads    R, P decoding grid: P sentences for each of R latent rows

Contents (in the paper's order, leaves first: the translator of 4 is part of 3's WorldModel; 1-9 are the whole
method, 10-11 run it):
    1. Config             2. Math helpers (symlog, two-hot, lambda-return)
    3. World model (Section 3): grid and pixel encoder/decoder pairs, LayerNorm GRU, RSSM, heads, KL balancing,
       WorldModel, the posterior filter of Algorithm 1 lines 4-5
    4. Translator (Section 4): f_phi, T_enc, T_dec, greedy decoding with a key/value cache
    5. Data (Algorithm 1 lines 3-7, 10, 14-15): episode records, exploration, Replay, translation windows
    6. The Algorithm 1 update       7. DreamerV3 actor-critic, also from replayed posterior states
    8. Algorithm 2 (Section 5): entailment, first-hit / naive / extrinsic rewards, a plan's predicted end
    9. Evaluators (Section 6.1): held-out windows, real success, plans vs execution (Crafter, AI2THOR), TVD
   10. Experiments: one table row per environment, Algorithm 1 as one loop, the BabyAI phases, main()
   11. Plumbing: metric rows, plots, checkpoints
   12. Beyond the paper (optional, --prior-components): a mixture prior for coherent stochastic outcomes
"""

import argparse
import dataclasses
import functools
import json
import logging
import math
import os
import signal
import sys
import textwrap
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from sacrebleu.metrics import BLEU
from tqdm import tqdm

import envs
import narrators

logging.getLogger("sacrebleu").setLevel(logging.ERROR)  # it warns on every sentence-level score


# ==== 1. Config ========================================================================================

def flag(default, help_text, saved=False, **kw):
    """A Config field: its command-line flag's help text, and whether a checkpoint must match it (saved)."""
    return field(default=default, metadata={"help": help_text, "saved": saved, **kw})

ENV_DEFAULTS = {"babyai": {"horizon": 31, "eval_episodes": 10},  # a flag given always wins
                "teleport": {"horizon": 15, "eval_episodes": 15},
                # windows up to 16 cut a 16 x 64 chunk into ~130: the translator trains on nearly all of them, as the
                # paper authors' 64 windows of 16 cover their whole batch
                "crafter": {"horizon": 15, "eval_episodes": 15, "window": 16, "trans_windows": 128,
                            "eval_steps": 10_000},
                "thor": {"horizon": 15, "eval_episodes": 15, "window": 16, "trans_windows": 128, "eval_steps": 10_000}}
PER_ENV = {k for defaults in ENV_DEFAULTS.values() for k in defaults}
# --scale paper: DreamerV3's "L" model size (its 2023 paper, ~77M parameters) at the paper's train ratio 512 and
# 1M env steps, with the translator of the paper's authors; for a GPU. Their own Crafter runs used ~100M
# parameters with a block-diagonal GRU (deter 6144), which the plain GRU here does not have. A flag given wins.
PAPER_SCALE = {"deter": 2048, "hidden": 768, "cnn_depth": 64, "stoch": 32, "classes": 32, "d_model": 256,
               "heads": 2, "ff": 256, "train_every": 2, "env_steps": 1_000_000, "eval_steps": 50_000}
ONLINE_ONLY, OFFLINE_ONLY = ("env_steps", "prefill", "train_every", "horizon", "actor_lr", "critic_lr", "entropy",
                             "gamma", "lam"), ("explore_steps", "updates")

@dataclass
class Config:
    env: str = flag("babyai", "babyai (language goals, Algorithm 2), teleport (online, TVD of sampled plans), "
                    "crafter or thor (online, plan translation vs execution; thor needs an AI2THOR build)", True,
                    choices=list(ENV_DEFAULTS))
    layout_seed: int = flag(100, "BabyAI layout (100 holds each of the paper's four goal objects once)", True)
    world_seed: int = flag(0, "crafter: the one world of the run, rebuilt by every reset", True)
    thor_executable: str = flag("", "thor: an AI2THOR 5.0.0 simulator build to start; empty: the one ai2thor "
                                "downloads, where the network allows")
    seed: int = flag(0, "seed of everything random in training: env, exploration, replay, networks", True)
    device: str = flag("cpu", "torch device, e.g. cpu or cuda")
    precision: str = flag("auto", "actor-critic and online imagination in bf16 (DreamerV3's mixed precision: matrix "
                          "products in bfloat16; parameters, h, distributions and losses in float32) or fp32; "
                          "auto: bf16 where the hardware computes it natively (a CPU with AMX, a GPU with bfloat16)",
                          choices=["auto", "bf16", "fp32"])
    scale: str = flag("laptop", "model sizes: laptop (the defaults, sized for 2 CPU cores) or paper (DreamerV3's L "
                      "size, train ratio 512, 1M env steps; for --device cuda)", choices=["laptop", "paper"])
    run_dir: str = flag("", "checkpoints and metrics (default runs/babyai-layout<L>, runs/teleport[-detached]-seed<S>, "
                        "runs/crafter[-detached]-world<W>-seed<S>, runs/thor[-detached]-seed<S>)")
    retrain: bool = flag(False, "train anew even if the run directory holds a finished model")
    checkpoint_every: int = flag(250, "updates between resumable checkpoints")
    # data (Section 6.1.2: 50K steps of a uniform random policy, no reward, no termination)
    explore_steps: int = flag(50_000, "babyai: env steps of uniform-random exploration to train on", True)
    eval_windows: int = flag(2000, "babyai: held-out windows the translation report is measured on")
    heldout_episodes: int = flag(64, "babyai: episodes of random play (of the layout's step limit) the held-out "
                                 "windows are drawn from")
    # world model (DreamerV3)
    deter: int = flag(256, "size of the deterministic state h", True)
    stoch: int = flag(16, "number of categorical latent groups S in z", True)
    classes: int = flag(16, "classes K per latent group", True)
    hidden: int = flag(256, "width of the MLPs", True)
    cnn_depth: int = flag(8, "crafter, thor: channels of the first convolution (doubling down to 4x4)", True)
    unimix: float = flag(0.01, "uniform mix into prior and posterior probabilities", True)
    free_bits: float = flag(1.0, "KL free bits (nats, on the KL summed over groups)", True)
    prior_components: int = flag(1, "components C of the prior p(z'|h): 1 is DreamerV3's S independent groups (the "
                                 "paper's); more is the optional mixture prior, which draws one outcome c ~ p(c|h) "
                                 "first, then the groups given h and c", True)
    beta_pred: float = flag(1.0, "weight of the prediction (reconstruction, reward, continue) loss", True)
    beta_dyn: float = flag(0.5, "weight of KL(sg(post) || prior)", True)
    beta_rep: float = flag(0.1, "weight of KL(post || sg(prior))", True)
    wm_lr: float = flag(3e-4, "world-model and translator learning rate (Adam)", True)
    batch: int = flag(16, "replayed sequences per update", True)
    seq_len: int = flag(64, "steps per replayed sequence", True)
    updates: int = flag(2000, "babyai: world-model updates", True)
    # translator (Section 4)
    d_model: int = flag(128, "translator width d", True)
    heads: int = flag(4, "attention heads", True)
    enc_layers: int = flag(2, "transformer encoder layers", True)
    dec_layers: int = flag(2, "transformer decoder layers", True)
    ff: int = flag(256, "transformer feed-forward width", True)
    dropout: float = flag(0.1, "transformer dropout", True)
    window: int = flag(32, "longest latent window M the translator reads (>= horizon + 1)", True)
    max_tokens: int = flag(96, "longest sentence N in tokens, BOS and EOS included", True)
    trans_windows: int = flag(48, "windows per update the translator trains on (a random subset of the cut)", True)
    beta_trans: float = flag(10.0, "weight of the translation loss in the world-model loss", True)
    detach_translator: bool = flag(False, "option (b): stop translation gradients at the latents", True)
    # behaviour: Algorithm 2 on babyai, online DreamerV3 elsewhere
    horizon: int = flag(None, "imagined steps of a rollout: the actor-critic's horizon, the plan evaluator's plan "
                        "length, the step limit of real babyai episodes (babyai 31, the paper's; teleport 15)", True)
    goal: str = flag(None, "babyai: language goal, e.g. 'go to the blue ball'; without one, only the world model")
    reward: str = flag("translation", "babyai: how imagined states are rewarded: translation (the first prefix "
                       "entailing the goal, the paper's), naive (the whole plan), extrinsic (a reward head on the "
                       "true goal test)", choices=["translation", "naive", "extrinsic"])
    world_model: str = flag("", "a saved world_model.pt / somniloquy.pt to use (default: the run directory's)")
    policy_updates: int = flag(500, "babyai: actor-critic updates inside the frozen world model")
    imag_batch: int = flag(64, "babyai: imagined rollouts per policy update, all from the start state")
    actor_lr: float = flag(1e-4, "actor learning rate (Adam)", True)
    critic_lr: float = flag(1e-4, "critic learning rate (Adam)", True)
    entropy: float = flag(3e-4, "entropy bonus on the normalised advantage", True)
    gamma: float = flag(0.997, "discount", True)
    lam: float = flag(0.95, "lambda of the lambda-returns", True)
    eval_every: int = flag(25, "babyai: policy updates between real-environment evaluations")
    eval_episodes: int = flag(None, "real episodes per evaluation (babyai 10; online 15, the paper's)")
    # online training (Algorithm 1 with acting; research questions 1-3)
    env_steps: int = flag(30_000, "online: env steps of training, prefill included", True)
    prefill: int = flag(2_000, "online: uniform-random steps collected before training starts", True)
    train_every: int = flag(16, "online: env steps per update of world model + translator + actor-critic (train "
                            "ratio = batch * seq-len / train-every replayed steps per env step)", True)
    eval_steps: int = flag(5_000, "online: env steps between evaluations (crafter, thor 10000)")
    tvd_plans: int = flag(30, "teleport: plans with sampled latents drawn from each start state")
    log_every: int = flag(50, "updates between metric lines")

SAVED = tuple(f.name for f in dataclasses.fields(Config) if f.metadata["saved"])
# What a saved world model, or an online run, was trained with; a checkpoint that differs is not reused.
WORLD_MODEL_KEYS = tuple(k for k in SAVED if k not in ONLINE_ONLY)
ONLINE_KEYS = tuple(k for k in SAVED if k not in OFFLINE_ONLY)

def parse_config(argv=None) -> Config:
    # prog: called in-process (a test, a notebook) argparse would name the caller, not this file
    parser = argparse.ArgumentParser(prog="somniloquy.py", description=__doc__.split("\n\n")[0])
    for f in dataclasses.fields(Config):
        per_env = f.name in PER_ENV
        name, shown = "--" + f.name.replace("_", "-"), "per environment" if per_env else f.default
        kw = {"action": argparse.BooleanOptionalAction if per_env else "store_true"} if f.type is bool else \
            {"type": f.type, "choices": f.metadata.get("choices")}  # a per-env switch can be turned off: --no-...
        parser.add_argument(name, default=None, help=f"{f.metadata['help']} (default: {shown})", **kw)
    given = {k: v for k, v in vars(parser.parse_args(argv)).items() if v is not None}  # None: not given
    preset = PAPER_SCALE if given.get("scale") == "paper" else {}
    cfg = Config(**{**ENV_DEFAULTS[given.get("env", Config.env)], **preset, **given})
    for f in dataclasses.fields(Config):  # every count is positive
        if f.type is int and f.name not in ("seed", "layout_seed", "world_seed") and getattr(cfg, f.name) <= 0:
            parser.error(f"--{f.name.replace('_', '-')} must be positive, got {getattr(cfg, f.name)}")
    checks = [(cfg.d_model % cfg.heads == 0, f"--d-model ({cfg.d_model}) must be divisible by --heads ({cfg.heads})"),
              (cfg.max_tokens >= 3, "--max-tokens must be at least 3 (BOS, one word, EOS)"),
              (0 <= cfg.unimix < 1 and 0 <= cfg.dropout < 1, "--unimix and --dropout must lie in [0, 1)"),
              (cfg.explore_steps >= cfg.seq_len, f"--explore-steps must be at least --seq-len ({cfg.seq_len})"),
              (cfg.env == "babyai" or cfg.goal is None, "--goal is for --env babyai; the others train on their reward"),
              (cfg.env == "babyai" or cfg.seq_len <= cfg.prefill < cfg.env_steps,
               f"--prefill ({cfg.prefill}) must be at least --seq-len and below --env-steps ({cfg.env_steps})"),
              (cfg.horizon < cfg.window, f"--horizon ({cfg.horizon}) must be below --window ({cfg.window}): the "
                                         "translator reads at most --window latent states"),
              (not cfg.device.startswith("cuda") or torch.cuda.is_available(), "--device cuda: torch sees no GPU")]
    for ok, message in checks:
        if not ok:
            parser.error(message)
    return cfg


# ==== 2. Math helpers ==================================================================================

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
    out = torch.zeros(*x.shape, len(bins), device=x.device, dtype=y.dtype)  # scattered: no (..., 255) one-hots
    return out.scatter_(-1, lo.unsqueeze(-1), (1 - w_hi).unsqueeze(-1)).scatter_add_(
        -1, hi.unsqueeze(-1), w_hi.unsqueeze(-1))  # (..., 255)

def two_hot_decode(logits, bins=TWO_HOT_BINS):
    return symexp((logits.softmax(-1) * bins.to(logits.device)).sum(-1))  # (...) (a product would be bf16 in autocast)

def categorical(probs, generator=None):
    """Indices (..., 1) drawn from probabilities (..., K) by inverse CDF: one uniform number per draw, where
    Gumbel-max would need K (imagination draws millions of latent classes per update)."""
    u = torch.rand((*probs.shape[:-1], 1), generator=generator, device=probs.device, dtype=probs.dtype)
    return (probs.cumsum(-1) < u).sum(-1, keepdim=True).clamp(max=probs.shape[-1] - 1)  # (..., 1)

def unimix_log_probs(logits, unimix):
    """DreamerV3's uniform mix: log((1 - u) softmax(logits) + u / n) over the last axis of n classes, so that no
    class of a latent or an action ever has probability 0 (a KL to it stays finite, exploration never stops)."""
    return torch.log((1 - unimix) * logits.softmax(-1) + unimix / logits.shape[-1])  # (..., n)

def lambda_return(reward, cont, value, lam=0.95, gamma=0.997):
    """TD(lambda) returns along an imagined trajectory, bootstrapped with the critic.

    Timeline (index = state; the reward of a transition belongs to the state it leads to):
        state      s_0   s_1   s_2  ...  s_L
        reward           r_1   r_2  ...  r_L      r_t: received on arriving in s_t
        cont       c_0   c_1   c_2  ...  c_L      c_t = 0: s_t is terminal
        value      v_0   v_1   v_2  ...  v_L
        R_t = r_{t+1} + gamma * c_{t+1} * ((1 - lam) * v_{t+1} + lam * R_{t+1}),   R_L = v_L
    reward, cont, value: (..., L+1). Returns (..., L), the returns of s_0..s_{L-1}.
    """
    ret = value[..., -1]
    out = []
    for t in reversed(range(reward.shape[-1] - 1)):
        ret = reward[..., t + 1] + gamma * cont[..., t + 1] * ((1 - lam) * value[..., t + 1] + lam * ret)
        out.append(ret)
    return torch.stack(out[::-1], -1)  # (..., L)

def mixed_precision(cfg):
    """DreamerV3's mixed precision, for the actor-critic and online imagination (products of thousands of rows):
    matrix products in bfloat16; every output that parameterises a distribution is cast back (the ``.float()``
    calls), so samples, KLs and losses are float32, and so is h. Where rows are few (the world model's scan, BabyAI's
    64 plans) the casts cost more than bfloat16 saves on a CPU, so those stay float32."""
    device = torch.device(cfg.device).type
    native = (torch.cuda.is_bf16_supported() if device == "cuda" else torch.cpu._is_amx_tile_supported())
    on = cfg.precision == "bf16" or (cfg.precision == "auto" and native)
    return torch.autocast(device, dtype=torch.bfloat16, enabled=on)

def sinusoidal_positions(length, dim):
    pos = torch.arange(length).unsqueeze(1)  # (length, 1)
    freq = torch.exp(torch.arange(0, dim, 2) * (-math.log(10000.0) / dim))  # (dim/2,)
    table = torch.zeros(length, dim)
    table[:, 0::2], table[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
    return table  # (length, dim)


# ==== 3. World model (paper Section 3: DreamerV3's RSSM) ===============================================

def mlp(inp, hidden, out, layers=1):
    """DreamerV3 MLP: (Linear -> LayerNorm -> SiLU) x layers -> Linear."""
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden, bias=False), nn.LayerNorm(hidden), nn.SiLU()]
        d = hidden
    return nn.Sequential(*mods, nn.Linear(d, out))

# --- Observation encoders and decoders: one pair per kind of observation, one interface -------------------
# Encoder(obs_space, hidden, embed, depth) reads the observation entries ``keys`` (B, T, ...) -> (B, T, E);
# Decoder(obs_space, feat, hidden, depth).nll(feat, obs) -> (B, T), the negative log-likelihood of the
# observation. ``depth`` is the convolutional pair's channel width; the environment's table row picks the pair.
#
# A symbolic grid (MiniGrid's 7x7x3 egocentric view): each cell holds (object, colour, state) indices;
# one-hot is the natural input and a per-cell categorical the natural likelihood (no symlog on one-hot inputs).

GRID_CHANNELS = (11, 6, 3)  # object, colour, state index ranges in MiniGrid
N_DIRECTIONS = 4

def grid_one_hot(obs):
    image = obs["image"].long()  # (B, T, 7, 7, 3)
    parts = [F.one_hot(image[..., c], n).flatten(-3) for c, n in enumerate(GRID_CHANNELS)]
    parts.append(F.one_hot(obs["direction"].long(), N_DIRECTIONS))
    return torch.cat(parts, -1).float()  # (B, T, 49*20 + 4)

def grid_cells(obs_space):
    return obs_space["image"].shape[0] * obs_space["image"].shape[1]

class GridEncoder(nn.Module):
    keys = ("image", "direction")

    def __init__(self, obs_space, hidden, embed, depth=None):
        super().__init__()
        self.net = mlp(grid_cells(obs_space) * sum(GRID_CHANNELS) + N_DIRECTIONS, hidden, embed, layers=2)

    def forward(self, obs):
        return self.net(grid_one_hot(obs))  # (B, T, E)

class GridDecoder(nn.Module):
    def __init__(self, obs_space, feat, hidden, depth=None):
        super().__init__()
        self.cells = grid_cells(obs_space)
        self.net = mlp(feat, hidden, self.cells * sum(GRID_CHANNELS) + N_DIRECTIONS, layers=2)

    def nll(self, feat, obs):
        """Negative log-likelihood of the observation, summed over cells and channels: (B, T)."""
        out = self.net(feat).float()  # (B, T, cells*20 + 4)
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

# Pixels (Crafter's 64x64 RGB frame), DreamerV3's pair: stride-2 convolutions (kernel 4) with LayerNorm over
# channels and SiLU halve the image down to 4x4 while the channels double from ``depth``; the decoder is the
# mirror image, from a linear layer to 4x4 up to the full frame. The likelihood is DreamerV3's: a unit
# Gaussian on pixels in [0, 1], i.e. the squared error summed over pixels and channels.

class ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of each pixel (N, C, H, W), as DreamerV3 normalises its convolutions."""

    def forward(self, x):
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

def conv_widths(obs_space, depth):
    """Channels after each stride-2 stage, down to 4x4: 64x64 -> depth * (1, 2, 4, 8)."""
    return [depth * 2 ** i for i in range(int(math.log2(obs_space["image"].shape[0] // 4)))]

class ConvEncoder(nn.Module):
    keys = ("image",)

    def __init__(self, obs_space, hidden, embed, depth=16):
        super().__init__()
        layers, c = [], obs_space["image"].shape[-1]
        for width in conv_widths(obs_space, depth):
            layers += [nn.Conv2d(c, width, 4, 2, 1, bias=False), ChannelNorm(width), nn.SiLU()]
            c = width
        self.net, self.out = nn.Sequential(*layers), nn.Linear(c * 16, embed)

    def forward(self, obs):
        x = obs["image"].flatten(0, 1).permute(0, 3, 1, 2).float() / 255.0 - 0.5  # (B*T, 3, 64, 64)
        return self.out(self.net(x).flatten(1)).unflatten(0, obs["image"].shape[:2])  # (B, T, E)

class ConvDecoder(nn.Module):
    def __init__(self, obs_space, feat, hidden, depth=16):
        super().__init__()
        widths = conv_widths(obs_space, depth)[::-1]  # depth * (8, 4, 2, 1)
        self.inp = nn.Linear(feat, widths[0] * 16)
        layers = []
        for c, width in zip(widths, widths[1:]):
            layers += [nn.ConvTranspose2d(c, width, 4, 2, 1, bias=False), ChannelNorm(width), nn.SiLU()]
        self.net = nn.Sequential(*layers, nn.ConvTranspose2d(widths[-1], obs_space["image"].shape[-1], 4, 2, 1))

    def mean(self, feat):
        x = self.inp(feat.flatten(0, -2)).unflatten(-1, (-1, 4, 4))  # (n, 8*depth, 4, 4)
        x = self.net(x).float() + 0.5  # (n, 3, 64, 64) in ~[0, 1]
        return x.permute(0, 2, 3, 1).unflatten(0, feat.shape[:-1])  # (..., 64, 64, 3)

    def nll(self, feat, obs):
        return (self.mean(feat) - obs["image"].float() / 255.0).square().sum((-3, -2, -1))  # (B, T)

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
    """The latent state s_hat = feat = [h, z]: h (.., D) deterministic, z (.., S*K) S one-hot categoricals."""

    def __init__(self, embed, actions, deter=256, stoch=16, classes=16, hidden=256, unimix=0.01):
        super().__init__()
        self.S, self.K, self.D, self.A, self.unimix = stoch, classes, deter, actions, unimix
        self.img_in = nn.Sequential(nn.Linear(stoch * classes + actions, hidden, bias=False),
                                    nn.LayerNorm(hidden), nn.SiLU())
        self.gru = LayerNormGRU(hidden, deter)
        self.prior_net = mlp(deter, hidden, self.prior_size())
        self.posterior_net = mlp(deter + embed, hidden, stoch * classes)

    def prior_size(self):
        return self.S * self.K  # the prior net's outputs: one logit per class of each group

    @staticmethod
    def feat(h, z):
        return torch.cat([h, z], -1)  # (..., F) = concat(h, flatten(z)), Algorithm 1 line 13

    def split(self, feat):
        return feat[..., :self.D], feat[..., self.D:]  # h (..., D), z (..., S*K)

    def initial(self, batch, device):
        return torch.zeros(batch, self.D, device=device), torch.zeros(batch, self.S * self.K, device=device)

    def log_probs(self, logits):
        """A net's flat logits (..., S*K) -> unimixed log-probabilities (..., S, K), for sampling and the KL."""
        return unimix_log_probs(logits.float().unflatten(-1, (-1, self.K)), self.unimix)  # (..., S, K)

    @staticmethod
    def sample(log_probs, generator=None):
        """Straight-through one-hot sample, flattened: (..., S, K) -> (..., S*K). Without gradients (imagination)
        the straight-through terms are skipped: they add zero."""
        probs = log_probs.softmax(-1)  # (..., S, K)
        onehot = torch.zeros_like(probs).scatter_(-1, categorical(probs, generator), 1.0)  # (..., S, K)
        return (onehot + probs - probs.detach() if torch.is_grad_enabled() else onehot).flatten(-2)  # (..., S*K)

    def step(self, h, z, action):
        """One recurrent step: (B, D), (B, S*K), (B, A) one-hot -> h' (B, D)."""
        return self.gru(self.img_in(torch.cat([z, action], -1)), h)

    def prior(self, h):
        """p(z' | h): log-probabilities (..., S, K) of S independent groups. An outcome spread over several groups
        can therefore be sampled mixed with another (a "chimera"); section 12 offers a prior that cannot."""
        return self.log_probs(self.prior_net(h))

    def sample_prior(self, h, generator=None):
        return self.sample(self.prior(h), generator)  # z' ~ p(z' | h): (..., D) -> (..., S*K)

    def prior_mode(self, h):
        """The most probable z' of each group, one-hot: (..., D) -> (..., S*K)."""
        return F.one_hot(self.prior(h).argmax(-1), self.K).float().flatten(-2)  # (..., S*K)

    def kl_losses(self, post, h, free_bits):
        """DreamerV3's KL balancing: L_dyn trains the prior towards the posterior, L_rep the posterior towards the
        prior; each is clipped below at ``free_bits`` nats per step, so a KL already that small gives no gradient.
        post (B, T, S, K) log-probabilities, h (B, T, D) -> two scalars."""
        prior = self.prior(h)  # (B, T, S, K)
        dyn = kl_categorical(post.detach(), prior).clamp(min=free_bits)  # (B, T)
        rep = kl_categorical(post, prior.detach()).clamp(min=free_bits)  # (B, T)
        return dyn.mean(), rep.mean()

    def observe_step(self, h, z, action, embed, is_first, generator=None):
        """One filtering step: (B, D), (B, S*K), (B, A), (B, E), (B,) -> h_t, z_t, posterior log-probabilities.

        Where is_first, h, z *and the previous action* are reset to zero, so no information leaks across an
        episode start (forgetting the action is a classic port bug)."""
        keep = (1.0 - is_first.float()).unsqueeze(-1)  # (B, 1)
        h = self.step(h * keep, z * keep, action * keep)  # (B, D)
        post = self.log_probs(self.posterior_net(torch.cat([h, embed], -1)))  # (B, S, K)
        return h, self.sample(post, generator), post

    def observe(self, embed, action, is_first, generator=None):
        """Posterior pass over a replayed chunk: embed (B, T, E), action (B, T, A) one-hot of a_{t-1} (the
        action that led to x_t), is_first (B, T). Returns h (B, T, D), z (B, T, S*K), post (B, T, S, K)."""
        h, z = self.initial(embed.shape[0], embed.device)
        hs, zs, posts = [], [], []
        for a, e, first in zip(action.unbind(1), embed.unbind(1), is_first.unbind(1)):  # unbind: one backward, not T
            h, z, post = self.observe_step(h, z, a, e, first, generator)
            hs.append(h), zs.append(z), posts.append(post)
        return torch.stack(hs, 1), torch.stack(zs, 1), torch.stack(posts, 1)

    @torch.no_grad()
    def imagine(self, h, z, horizon, policy, generator=None, mode=False):
        """Dreaming: ``horizon`` steps in the prior from (h, z) (B, D), (B, S*K), no observation.

        ``policy`` is either a function feat (B, F) -> action ids (B,) (a policy rollout, Algorithm 2 line 3)
        or a (B, L) tensor of given action ids (an open-loop rollout of real actions). ``mode``: each step takes
        the prior's mode instead of a sample, the one most likely future (the plan evaluator's).
        Returns feats (B, L+1, F) of s_hat_0..s_hat_L and actions (B, L); a_t leads from s_hat_t to s_hat_{t+1}.
        """
        feats, actions = [self.feat(h, z)], []
        for t in range(horizon):
            a = policy[:, t] if torch.is_tensor(policy) else policy(feats[-1])  # (B,)
            h = self.step(h, z, F.one_hot(a, self.A).float())  # (B, D)
            z = self.prior_mode(h) if mode else self.sample_prior(h, generator)  # (B, S*K): never the posterior
            feats.append(self.feat(h, z)), actions.append(a)
        return torch.stack(feats, 1), torch.stack(actions, 1)

def kl_categorical(p, q):
    """KL(p || q) of S independent categoricals given as log-probabilities, summed over groups: (..., S, K) -> (...)."""
    return (p.softmax(-1) * (p - q)).sum((-2, -1))  # softmax of log-probabilities is their exp, renormalised

class TwoHotHead(nn.Module):
    """Reward or critic head: 255-bin two-hot in symlog space, output zero-initialised (predicts 0 at first)."""

    def __init__(self, feat, hidden):
        super().__init__()
        self.net = mlp(feat, hidden, len(TWO_HOT_BINS), layers=2)
        nn.init.zeros_(self.net[-1].weight), nn.init.zeros_(self.net[-1].bias)

    def forward(self, feat):
        return self.net(feat).float()  # (..., 255) logits

    def loss(self, feat, target):
        return -(two_hot(target, TWO_HOT_BINS.to(feat.device)) * self(feat).log_softmax(-1)).sum(-1)  # (...)

    def predict(self, feat):
        return two_hot_decode(self(feat))  # (...)

class WorldModel(nn.Module):
    """Encoder, RSSM, decoder, reward and continue heads, and Somniloquy's translator f_trans (Section 4,
    defined below). ``obs_pair`` is the (Encoder, Decoder) classes of the environment's observations."""

    def __init__(self, obs_pair, obs_space, actions, vocab, cfg: Config):
        super().__init__()
        self.cfg, self.actions, self.vocab = cfg, actions, vocab
        self.feat_size = feat = cfg.deter + cfg.stoch * cfg.classes  # F, the size of s_hat = [h, z]
        self.encoder = obs_pair[0](obs_space, cfg.hidden, cfg.hidden, cfg.cnn_depth)
        rssm = (functools.partial(MixturePriorRSSM, components=cfg.prior_components)  # section 12, beyond the paper
                if cfg.prior_components > 1 else RSSM)
        self.rssm = rssm(cfg.hidden, actions, cfg.deter, cfg.stoch, cfg.classes, cfg.hidden, cfg.unimix)
        self.decoder = obs_pair[1](obs_space, feat, cfg.hidden, cfg.cnn_depth)
        self.reward = TwoHotHead(feat, cfg.hidden)  # trained only where the replay holds rewards
        self.cont = mlp(feat, cfg.hidden, 1, layers=2)  # logit of "not terminal", likewise
        self.translator = Translator(feat, len(vocab), cfg.d_model, cfg.heads, cfg.enc_layers, cfg.dec_layers,
                                     cfg.ff, cfg.dropout, cfg.window, cfg.max_tokens)

    def observe(self, batch, generator=None):
        """Posterior pass over a replayed chunk: feat (B, T, F), h (B, T, D), posterior logits (B, T, S, K).
        An evaluator passes its own ``generator``; training draws from torch's global one."""
        embed = self.encoder(batch["obs"])  # (B, T, E)
        action = F.one_hot(batch["action"], self.actions).float()  # (B, T, A)
        h, z, post = self.rssm.observe(embed, action, batch["is_first"], generator)
        return self.rssm.feat(h, z), h, post

    def continues(self, feat):
        return torch.sigmoid(self.cont(feat).float()).squeeze(-1)  # (...) the predicted P(not terminal)

class PosteriorFilter:
    """The posterior state (h_t, z_t) of a real episode, updated one observation at a time (Alg. 1 lines 4-5)."""

    def __init__(self, wm, generator=None):
        self.wm, self.generator, self.device = wm, generator, next(wm.parameters()).device

    @torch.no_grad()
    def _update(self, obs, action, is_first):
        x = {k: torch.as_tensor(np.asarray(obs[k]), device=self.device)[None, None] for k in self.wm.encoder.keys}
        embed = self.wm.encoder(x)[:, 0]  # (1, E)
        a = F.one_hot(torch.tensor([action], device=self.device), self.wm.actions).float()  # (1, A)
        self.h, self.z, self.post = self.wm.rssm.observe_step(self.h, self.z, a, embed, torch.tensor(
            [is_first], device=self.device), self.generator)  # (1, D), (1, S*K), (1, S, K)

    def reset(self, obs):
        self.h, self.z = self.wm.rssm.initial(1, self.device)
        self._update(obs, 0, True)
        return self

    def step(self, obs, action):
        self._update(obs, action, False)

    @property
    def feat(self):
        return self.wm.rssm.feat(self.h, self.z)  # (1, F)


# ==== 4. Translator (Section 4): linear latent embedding f_phi, transformer encoder T_enc, decoder T_dec ====
# Written out instead of nn.Transformer so that decoding can keep a key/value cache: greedy decoding then
# costs one token's compute per step instead of recomputing the whole prefix.

class Attention(nn.Module):
    def __init__(self, d, heads, dropout):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)

    def keys_values(self, context):
        k, v = self.kv(context).unflatten(-1, (2, self.heads, -1)).unbind(-3)  # 2 x (W, M, nh, d/nh)
        return k.transpose(1, 2), v.transpose(1, 2)  # (W, nh, M, d/nh)

    def forward(self, x, k, v, mask=None, causal=False):
        q = self.q(x).unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (W, nh, Lq, d/nh)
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
        """x (W, n, d), n tokens or latents; memory_kv: cross-attention keys/values (W, nh, M, d/nh) of the latents."""
        y = self.norm1(x)
        x = x + self.drop(self.self_attn(y, *self.self_attn.keys_values(y), causal=causal))
        if self.cross_attn is not None:
            x = x + self.drop(self.cross_attn(self.norm2(x), *memory_kv, mask=memory_mask))
        return x + self.drop(self.ff(x))

    def decode_step(self, x, cache, n, memory_kv, memory_mask):
        """Greedy step n for R x P sentences at once: x (R, P, d) is each sentence's newest token.

        Self-attention has a single query per sentence and reads the keys/values of tokens 0..n from
        ``cache`` (preallocated token-major (N, R, P, nh, d/nh) buffers, so writing step n is one contiguous
        block); with one query, a broadcast product beats both a fused attention kernel and thousands of tiny
        matmuls. All P sentences of row r share its memory, so cross-attention is one attention with P
        queries per row.
        """
        attn, nh = self.self_attn, self.self_attn.heads
        y = self.norm1(x)
        q = attn.q(y).unflatten(-1, (nh, -1))  # (R, P, nh, d/nh)
        k, v = attn.kv(y).unflatten(-1, (2, nh, -1)).unbind(-3)  # 2 x (R, P, nh, d/nh)
        cache["k"][n], cache["v"][n] = k, v
        keys, values = cache["k"][:n + 1], cache["v"][:n + 1]  # (n+1, R, P, nh, d/nh)
        weights = ((q * keys).sum(-1, keepdim=True) / math.sqrt(q.shape[-1])).softmax(0)  # (n+1, R, P, nh, 1)
        x = x + attn.out((weights * values).sum(0).flatten(-2))  # (R, P, d)
        q = self.cross_attn.q(self.norm2(x)).unflatten(-1, (nh, -1)).transpose(1, 2)  # (R, nh, P, d/nh)
        y = F.scaled_dot_product_attention(q, *memory_kv, attn_mask=memory_mask)  # (R, nh, P, d/nh)
        x = x + self.cross_attn.out(y.transpose(1, 2).flatten(-2))  # (R, P, d)
        return x + self.ff(x)

class Translator(nn.Module):
    """f_trans: latent states s_hat_{0:M} (W, M, F) -> word tokens l_{0:N}. ``pad``, ``bos``, ``eos`` are the
    ids of the vocabulary's special tokens (the narrators' Vocab puts them first: 0, 1, 2)."""

    def __init__(self, feat, vocab, d_model=128, heads=4, enc_layers=2, dec_layers=2, ff=256, dropout=0.1,
                 max_latents=32, max_tokens=96, pad=0, bos=1, eos=2):
        super().__init__()
        d, self.pad, self.bos, self.eos, self.max_tokens = d_model, pad, bos, eos, max_tokens
        self.embed_latent = nn.Linear(feat, d)  # f_phi of Algorithm 1 line 16
        self.embed_token = nn.Embedding(vocab, d)
        self.register_buffer("latent_pos", sinusoidal_positions(max_latents, d), persistent=False)
        self.register_buffer("token_pos", sinusoidal_positions(max_tokens, d), persistent=False)
        self.encoder = nn.ModuleList([TransformerLayer(d, heads, ff, dropout, False) for _ in range(enc_layers)])
        self.decoder = nn.ModuleList([TransformerLayer(d, heads, ff, dropout, True) for _ in range(dec_layers)])
        self.enc_norm, self.dec_norm = nn.LayerNorm(d), nn.LayerNorm(d)
        self.head = nn.Linear(d, vocab)
        self.drop = nn.Dropout(dropout)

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
        return self.head(self.dec_norm(x)).float()  # (W, N, V)

    def loss(self, feats, lengths, tokens, buckets=4):
        """Cross-entropy summed over the tokens of a sentence, averaged over sentences (line 19).

        Windows are sorted by sentence length and run in a few buckets, each padded only to its own longest
        sentence and window: the same loss as one padded batch, at a fraction of the compute.
        """
        n_tokens = (tokens != self.pad).sum(1)  # (W,)
        total = 0.0
        for idx in torch.argsort(n_tokens).tensor_split(min(buckets, len(tokens))):
            N, M = int(n_tokens[idx].max()), int(lengths[idx].max())
            logits = self(feats[idx, :M], lengths[idx], tokens[idx, :N - 1])  # (w, N-1, V)
            total = total + F.cross_entropy(logits.transpose(1, 2), tokens[idx, 1:N], ignore_index=self.pad,
                                            reduction="sum")
        return total / len(tokens)

    @torch.no_grad()
    def greedy(self, feats, lengths, goal=None):
        """Batched greedy decoding with a key/value cache; stops as soon as every sentence has ended.

        feats (R, M, F) are encoded once. lengths (R,): one sentence per row, translating its first
        lengths[r] latents; or (R, P): P sentences per row, e.g. all prefixes of a plan, which then share one
        encoder pass and one set of cross-attention keys/values.
        goal: the word ids of each clause (goal_word_ids), for the language reward, which only needs the first
        prefix of each plan that entails the goal: a sentence that has said the goal ends there, and so do the
        longer prefixes of its plan (their words are left unfinished: the reward never reads them).
        Returns word ids after BOS, (R, n) or (R, P, n), n < max_tokens, pad after each EOS.
        """
        R, M, _ = feats.shape
        grid, device = lengths.view(R, -1), feats.device  # (R, P)
        memory_kv = self.memory_kv(self.encode(feats))  # per layer 2 x (R, nh, M, d/nh)
        mask = self.memory_mask(lengths, M)  # (R, 1, P, M)
        tokens = torch.full(grid.shape, self.bos, dtype=torch.long, device=device)  # (R, P)
        done = torch.zeros(grid.shape, dtype=torch.bool, device=device)
        nh, d = self.decoder[0].self_attn.heads, self.embed_token.embedding_dim
        buffer = (self.max_tokens - 1, *grid.shape, nh, d // nh)  # (N, R, P, nh, d/nh)
        caches = [{"k": feats.new_empty(buffer), "v": feats.new_empty(buffer)} for _ in self.decoder]
        out = torch.full((*grid.shape, self.max_tokens - 1), self.pad, dtype=torch.long, device=device)
        rows = torch.arange(R, device=device)  # rows still being decoded
        for n in range(self.max_tokens - 1):
            x = self.embed_token(tokens) + self.token_pos[n]  # (r, P, d)
            for layer, kv, cache in zip(self.decoder, memory_kv, caches):
                x = layer.decode_step(x, cache, n, kv, mask)
            tokens = self.head(self.dec_norm(x)).float().argmax(-1).masked_fill(done, self.pad)  # (r, P)
            out[rows, :, n] = tokens
            done = done | (tokens == self.eos)
            if goal is not None and n + 1 >= len(goal[-1]):
                said = (out[rows, :, n + 1 - len(goal[-1]):n + 1] == goal[-1]).all(-1)  # (r, P) the last clause now
                if len(goal) > 1 and bool(said.any()):  # ... after the others, in order
                    where = said.nonzero(as_tuple=True)
                    said[where] = entails(out[rows, :, :n + 1][where], goal)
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


# ==== 5. Data: episode records, exploration, replay, translation windows (Algorithm 1 lines 3-7, 10, 14-15) ====
# Step t of an episode stores x_t (the observation entries), ``action`` a_{t-1} (the action that led to x_t,
# 0 at an episode start), ``is_first`` and the narrator state s_t (line 7); where the environment gives a
# reward, also ``reward`` r_t (received on arriving in x_t) and ``is_terminal`` (x_t ends the episode; a
# time-out does not):
#     step          0       1       2     ...
#     stored        x_0     x_1     x_2
#     action        0       a_0     a_1         a_{t-1} beside x_t
#     reward        0       r_1     r_2

def start_episode(obs, info, rewarded):
    """A new episode record: lists of the replay's keys, holding x_0."""
    ep = {**{k: [v] for k, v in obs.items()}, "action": [0], "is_first": [True],
          "narrator_state": [info["narrator_state"]]}
    return {**ep, "reward": [0.0], "is_terminal": [False]} if rewarded else ep

def record_step(ep, obs, action, reward, terminated, info):
    for key, value in (*obs.items(), ("action", action), ("is_first", False),
                       ("narrator_state", info["narrator_state"]), ("reward", reward), ("is_terminal", terminated)):
        if key in ep:
            ep[key].append(value)

def env_step(env, belief, action, episode=None):
    """Algorithm 1 lines 4-7: act in the real env, record the transition in ``episode`` (start_episode's lists; not
    recorded where None), filter the new observation into the posterior ``belief``. -> reward, episode over, info."""
    obs, reward, terminated, truncated, info = env.step(action)
    if episode is not None:
        record_step(episode, obs, action, reward, terminated, info)
    belief.step(obs, action)
    return reward, terminated or truncated, info

def finish_episode(ep):
    return {k: np.asarray(v) for k, v in ep.items()}

def explore(env, steps, rng, rewarded, desc="explore", episodes_at_most=None):
    """Uniform-random exploration in whole episodes (the env ends them), as a list of episode dicts."""
    episodes, total = [], 0
    with tqdm(total=steps, desc=desc, unit="step", dynamic_ncols=True) as bar:
        while total < steps and len(episodes) < (episodes_at_most or steps):
            obs, info = env.reset()
            ep, done = start_episode(obs, info, rewarded), False
            while not done and total < steps:
                action = int(rng.integers(env.action_space.n))
                obs, reward, terminated, truncated, info = env.step(action)
                record_step(ep, obs, action, reward, terminated, info)
                done, total = terminated or truncated, total + 1
                bar.update(1)
            episodes.append(finish_episode(ep))
    return episodes

class Replay:
    """Flat arrays of steps in arrival order, filled whole episodes at a time (the keys above). The arrays
    double when full, so adding an episode during online training costs its own length, not a copy of the
    whole buffer."""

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
        """Uniform chunks (B, T) (line 10); the first step of every chunk is marked is_first (DreamerV3)."""
        starts = rng.integers(0, len(self) - length + 1, size=batch)  # (B,)
        idx = starts[:, None] + np.arange(length)  # (B, T)
        out = {k: v[idx] for k, v in self.flat.items()}
        out["is_first"] = out["is_first"].copy()
        out["is_first"][:, 0] = True
        return out

def to_torch(chunk, obs_keys, device):
    """A replayed chunk as tensors: {"obs": {key: (B, T, ...)}, "action", "is_first"[, "reward", "is_terminal"]}."""
    return {"obs": {k: torch.as_tensor(chunk[k], device=device) for k in obs_keys},
            **{k: torch.as_tensor(chunk[k], device=device)
               for k in ("action", "is_first", "reward", "is_terminal") if k in chunk}}

def cut_windows(is_first, max_len, rng):
    """Line 14: cut each row of a chunk into consecutive windows of random length 1..max_len that never cross
    an episode start. is_first (B, T) bool -> int array (W, 3) of (row, start, length)."""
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

def sample_windows(episode_lengths, count, max_len, rng):
    """Random (episode, start, length) windows, lengths 1..max_len, each inside one episode (held-out data)."""
    ep = rng.integers(0, len(episode_lengths), size=count)
    lengths = np.minimum(rng.integers(1, max_len + 1, size=count), episode_lengths[ep])
    starts = (rng.random(count) * (episode_lengths[ep] - lengths + 1)).astype(np.int64)
    return np.stack([ep, starts, lengths], 1)  # (W, 3)

def gather_windows(feat, windows, max_len):
    """feat (B, T, F), windows (W, 3) -> padded window features (W, M, F) and lengths (W,)."""
    B, T, _ = feat.shape
    rows, starts, lengths = (torch.as_tensor(windows[:, i], device=feat.device) for i in range(3))
    offsets = torch.arange(max_len, device=feat.device)  # (M,)
    pos = (starts.unsqueeze(1) + offsets).clamp(max=T - 1)  # (W, M); padding repeats the last step
    return feat[rows.unsqueeze(1), pos], lengths  # (W, M, F), (W,)

def narrate_windows(narrate, vocab, states, windows, max_tokens):
    """Line 15: true states of each window -> padded token ids (W, N). Sentences longer than N are cut."""
    ids = [vocab.encode(narrate(states[b, s:s + n]))[:max_tokens] for b, s, n in windows]
    out = np.full((len(ids), max(map(len, ids))), narrators.PAD, dtype=np.int64)
    for i, seq in enumerate(ids):
        out[i, :len(seq)] = seq
    return out  # (W, N)


# ==== 6. The Algorithm 1 update: world model + translator (lines 9-20) =================================

def world_model_loss(wm: WorldModel, batch, windows, tokens):
    """L_model = beta_pred L_pred + beta_dyn L_dyn + beta_rep L_rep + beta_trans L_trans (line 20).

    batch: a replayed chunk as tensors; windows (W, 3) cut from it; tokens (W, N) the narrations.
    L_pred holds the reward and continue heads when the batch holds rewards; BabyAI's exploration is reward-
    and termination-free (Section 6.1.2), so there they stay untrained.
    Also returns the posterior feats (B, T, F), detached: the actor-critic's start states.
    """
    cfg = wm.cfg
    feat, h, post = wm.observe(batch)  # (B, T, F), (B, T, D), (B, T, S, K)        lines 11, 13
    dyn, rep = wm.rssm.kl_losses(post, h, cfg.free_bits)  # line 12
    pred = wm.decoder.nll(feat, batch["obs"]).mean()
    metrics = {}
    if "reward" in batch:
        metrics["loss/reward"] = wm.reward.loss(feat, batch["reward"].float()).mean()
        metrics["loss/cont"] = F.binary_cross_entropy_with_logits(  # the target is "not terminal"; a time-out
            wm.cont(feat).squeeze(-1), 1.0 - batch["is_terminal"].float())  # is not terminal
        pred = pred + metrics["loss/reward"] + metrics["loss/cont"]
    # Translation (lines 14-19): option (a) lets the loss shape the latents, option (b) detaches them
    src = feat.detach() if cfg.detach_translator else feat
    window_feats, lengths = gather_windows(src, windows, cfg.window)  # (W, M, F), (W,)
    trans = wm.translator.loss(window_feats, lengths, tokens)
    loss = cfg.beta_pred * pred + cfg.beta_dyn * dyn + cfg.beta_rep * rep + cfg.beta_trans * trans
    metrics = {"loss/pred": pred, "loss/dyn": dyn, "loss/rep": rep, "loss/trans": trans, **metrics}
    return loss, metrics, feat.detach()

def train_step(wm, opt, replay, narrate, cfg: Config, rng):
    """One world-model + translator update on a replayed batch; returns metrics (the gradient norm included)
    and the batch's posterior feats (B, T, F) with its is_terminal flags (B, T) (None where reward-free)."""
    chunk = replay.sample(cfg.batch, cfg.seq_len, rng)  # line 10
    windows = cut_windows(chunk["is_first"], cfg.window, rng)  # line 14
    if len(windows) > cfg.trans_windows:  # a random subset: the translator's cost grows with W
        windows = windows[rng.choice(len(windows), cfg.trans_windows, replace=False)]
    tokens = torch.as_tensor(narrate_windows(narrate, wm.vocab, chunk["narrator_state"], windows,
                                             cfg.max_tokens), device=cfg.device)  # line 15
    batch = to_torch(chunk, wm.encoder.keys, cfg.device)
    loss, metrics, feat = world_model_loss(wm, batch, windows, tokens)  # lines 11-19
    opt.zero_grad(set_to_none=True)
    loss.backward()
    metrics["grad_norm"] = nn.utils.clip_grad_norm_(wm.parameters(), 1000.0)
    opt.step()  # line 20
    return metrics, feat, batch.get("is_terminal")


# ==== 7. The DreamerV3 actor-critic, trained in imagination ============================================

class Actor(nn.Module):
    """pi(a_t | s_hat_t) over discrete actions, with DreamerV3's 1% uniform mix."""

    def __init__(self, feat, actions, hidden, unimix=0.01):
        super().__init__()
        self.net, self.actions, self.unimix = mlp(feat, hidden, actions, layers=2), actions, unimix

    def log_probs(self, feat):
        return unimix_log_probs(self.net(feat).float(), self.unimix)  # (..., A)

    def sample(self, feat, generator=None):
        return categorical(self.log_probs(feat).exp(), generator).squeeze(-1)  # (...)

    def greedy(self, feat):
        return self.log_probs(feat).argmax(-1)  # (...)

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
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, eps=1e-5, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=1e-5, fused=True)
        self.scale = ReturnScale()

    def update(self, feats, actions, reward, cont):
        """feats (B, L+1, F) and actions (B, L) from imagination; reward, cont (B, L+1) indexed by state.

        Weights: s_t counts with prod_{k=1..t} gamma * c_k, so s_0 counts fully, and a terminal state and
        everything after it not at all:
            t          0    1    2    3
            cont       1    1    0    0
            weight     1    g    0    0
        """
        cfg = self.cfg
        with mixed_precision(cfg):  # the three networks' forward passes; their outputs are float32
            value_logits = self.critic(feats)  # (B, L+1, 255): one critic pass serves the returns and its loss
            logp = self.actor.log_probs(feats[:, :-1])  # (B, L, A)
            with torch.no_grad():
                slow = self.slow_critic.predict(feats)  # (B, L+1)
        with torch.no_grad():
            value = two_hot_decode(value_logits)  # (B, L+1)
            ret = lambda_return(reward, cont, value, cfg.lam, cfg.gamma)  # (B, L)
            weight = torch.cumprod(cfg.gamma * cont, 1) / cfg.gamma  # (B, L+1); cont_0 = 1
            weight = weight[:, :-1]  # (B, L)
            scale = self.scale.update(ret)
            adv = (ret - value[:, :-1]) / scale  # (B, L)
        logp_a = logp.gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # (B, L)
        entropy = -(logp.exp() * logp).sum(-1)  # (B, L)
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

    def training_state(self):
        return {"modules": self.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "scale": (self.scale.low, self.scale.high)}

    def load_training_state(self, state):
        self.load_state_dict(state["modules"])
        self.actor_opt.load_state_dict(state["actor_opt"]), self.critic_opt.load_state_dict(state["critic_opt"])
        self.scale.low, self.scale.high = state["scale"]

def actor_critic_from_replay(wm, ac, feat, is_terminal, horizon):
    """The behaviour step of online DreamerV3: imagine ``horizon`` steps from *every* posterior state of the
    world model's replayed batch, rewarded by the learned reward head, discounted by the continue head.

    feat (B, T, F) posterior feats of the batch (detached), is_terminal (B, T).
    """
    h, z = wm.rssm.split(feat.flatten(0, 1))  # (B*T, D), (B*T, S*K): B*T start states
    with torch.no_grad(), mixed_precision(wm.cfg):
        feats, actions = wm.rssm.imagine(h, z, horizon, ac.actor.sample)  # (B*T, L+1, F), (B*T, L)
        reward = wm.reward.predict(feats)  # (B*T, L+1)
        cont = wm.continues(feats)  # (B*T, L+1)
        cont[:, 0] = 1.0 - is_terminal.flatten().float()  # a real terminal start leads nowhere
    return ac.update(feats, actions, reward, cont)


# ==== 8. Algorithm 2: a language goal -> reward, and a policy learnt inside the frozen world model (Section 5) ====

def start_state(wm, obs, batch):
    """Posterior of the (fixed) start state: h_0 (B, D) and B samples z_0 (B, S*K) (Alg. 2 input s_hat_0)."""
    belief = PosteriorFilter(wm).reset(obs)
    return belief.h.expand(batch, -1), wm.rssm.sample(belief.post.expand(batch, -1, -1))

def goal_word_ids(vocab, goal, device):
    """The word ids of each clause of a goal ((colour, type) each, narrators.parse_babyai_goal), as the narrator
    says them: a list of (k,) tensors, one for a single goal."""
    return [torch.tensor(vocab.encode(f"go to the {c} {t}")[1:-1], device=device) for c, t in goal]

def entails(ids, goal_ids):
    """Whether a translation says the goal's clauses in order, other words between them allowed (here: on word ids).
    For one clause this is the paper's entailment, the goal a substring of the translation. A sequence is read in
    order, not as one substring, because the narrator also says the objects visited between two clauses ("go to
    the red key then go to the grey box then go to the blue ball" did go to the key, then to the ball).
    ids (W, n), goal_ids: a list of (k,) clause ids -> (W,) bool."""
    W, n = ids.shape
    entailed = torch.ones(W, dtype=torch.bool, device=ids.device)
    start = torch.zeros(W, dtype=torch.long, device=ids.device)  # (W,) where the next clause may begin
    for clause in goal_ids:
        k = len(clause)
        if n < k:
            return torch.zeros(W, dtype=torch.bool, device=ids.device)
        at = torch.arange(n - k + 1, device=ids.device)  # (n-k+1,)
        said = (ids.unfold(1, k, 1) == clause.to(ids.device)).all(-1) & (at >= start[:, None])  # (W, n-k+1)
        entailed &= said.any(-1)
        start = torch.where(said, at, n).min(-1).values + k  # (W,) just after its first saying
    return entailed

def first_hit_reward(hit):
    """Section 5.1: reward 1 at the first s_t whose prefix translation entails the goal, continues 0 from there.

    hit (B, L+1) bool: f_trans(s_hat_{0:t+1}) entails the goal.
        t          0    1    2    3    4
        hit        0    0    1    1    0      (later prefixes still hold the goal phrase, or not: ignored)
        reward     0    0    1    0    0
        cont       1    1    0    0    0      s_2 is terminal: nothing after it earns or costs anything
    Returns reward, cont (B, L+1) float.
    """
    reached = torch.cumsum(hit.long(), 1) > 0  # (B, L+1)
    before = F.pad(reached[:, :-1], (1, 0))  # reached at an earlier step
    return (reached & ~before).float(), (~reached).float()

def translation_reward(wm, feats, goal_ids, block=8):
    """The B x L prefixes s_hat_{0:t+1}, t = 1..L, translated by batched greedy calls (Alg. 2 lines 5-13), ``block``
    consecutive prefix lengths of every plan per call. As the paper's loop over t breaks at the first prefix that
    entails the goal, a plan leaves the batch once one has: when the policy reaches its goal early, the longer
    prefixes of its plans are never decoded."""
    B, L1, _ = feats.shape
    hit = torch.zeros(B, L1, dtype=torch.bool, device=feats.device)  # (B, L+1): s_hat_0 alone is never rewarded
    rows = torch.arange(B, device=feats.device)  # plans that have not entailed the goal yet
    for first in range(2, L1 + 1, block):  # prefix lengths first .. last of s_hat_0 .. s_hat_{last-1}
        last = min(first + block - 1, L1)
        lengths = torch.arange(first, last + 1, device=feats.device).expand(len(rows), -1)  # (r, k)
        ids = wm.translator.greedy(feats[rows, :last], lengths, goal=goal_ids)  # (r, k, n)
        entailed = entails(ids.flatten(0, 1), goal_ids).view(len(rows), -1)  # (r, k)
        hit[rows, first - 1:last] = entailed
        rows = rows[~entailed.any(1)]
        if len(rows) == 0:
            break
    return first_hit_reward(hit)

def naive_reward(wm, feats, goal_ids):
    """The paper's naive language reward: translate the whole plan, reward 1 at its last state if it entails
    the goal; no termination."""
    B, L1, _ = feats.shape
    hit = entails(wm.translator.greedy(feats, torch.full((B,), L1, device=feats.device)), goal_ids)  # (B,)
    reward = torch.zeros(B, L1, device=feats.device)
    reward[:, -1] = hit.float()
    return reward, torch.ones_like(reward)

def extrinsic_reward(head, wm, feats, goal_ids):
    """The paper's extrinsic baseline: a reward head trained on the true goal test; no termination."""
    reward = head.predict(feats)  # (B, L+1)
    reward[:, 0] = 0.0  # the start state is not arrived in
    return reward, torch.ones_like(reward)

@torch.no_grad()
def posterior_features(wm, flat, chunk=650):
    """Posterior feats (n, F) of all n stored steps of a flat replay, filtered in chunks (is_first resets)."""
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
        feat, _, _ = wm.observe(to_torch(batch, wm.encoder.keys, wm.cfg.device))
        out.append(feat.flatten(0, 1)[:m])
    return torch.cat(out)  # (n, F)

def train_extrinsic_reward(wm, flat, goal_obj, cfg, rng, updates=2000, batch=1024):
    """Label the exploration data with the true goal test and train a reward head on the frozen latents.
    The reward of arriving in s_t is whether the goal is done in s_t (a sequence: its last clause, after the others:
    the latents must carry what came before)."""
    feats = posterior_features(wm, flat)  # (n, F)
    labels = torch.as_tensor(envs.babyai_goal_reached(flat["narrator_state"], goal_obj, flat["is_first"]),
                             dtype=torch.float32, device=cfg.device)  # (n,)
    head = TwoHotHead(feats.shape[1], cfg.hidden).to(cfg.device)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3, fused=True)
    for _ in range(updates):
        idx = torch.as_tensor(rng.integers(0, len(feats), batch), device=cfg.device)
        loss = head.loss(feats[idx], labels[idx]).mean()
        opt.zero_grad(), loss.backward(), opt.step()
    return head.requires_grad_(False), float(labels.mean())

# Where the world model predicts that the episode of a plan ends (paper Section 6.1.1: the plan evaluator
# stops there). feats (n, L+1, F) -> per plan the latent states up to and including its end, (n,).

def plan_lengths_from_continue(wm, feats):
    """Up to the first state the continue head calls terminal (all of them if none)."""
    terminal = wm.continues(feats[:, 1:]) < 0.5  # (n, L)
    first = terminal.float().argmax(1) + 2  # (n,): s_0 .. the terminal state
    return torch.where(terminal.any(1), first, torch.full_like(first, feats.shape[1]))

def plan_lengths_from_goal(wm, feats, goal_ids):
    """Up to the first prefix whose translation says the goal: where the language reward ends the rollout."""
    return translation_reward(wm, feats, goal_ids)[1].sum(1).long().clamp(max=feats.shape[1] - 1) + 1


# ==== 9. Evaluators (Section 6.1): translations vs the narration of what truly happened; real success ====
# Every evaluator draws from its own generators, seeded by the caller: evaluating more or less often, or
# with more plans, leaves the training run untouched.

BLEU4 = BLEU(smooth_method="none", effective_order=False)  # uniform weights, no smoothing, brevity penalty

def sentence_bleu4(hypothesis, reference):
    """Sentence BLEU-4 as the paper scores it (sacrebleu), in [0, 1]; under 4 words scores 0."""
    return BLEU4.sentence_score(hypothesis, [reference]).score / 100.0

def translate(wm, feats, lengths, chunk=500):
    """Greedy translations of windows feats (W, M, F), window w of its first lengths[w] latents, ``chunk`` windows a
    call (the decoding caches grow with W): W sentences."""
    return [wm.vocab.decode(ids) for i in range(0, len(feats), chunk)
            for ids in wm.translator.greedy(feats[i:i + chunk], lengths[i:i + chunk]).cpu()]

def scores(hyps, references):
    """Sentence BLEU-4 (W,) and exact match (W,) of W translations against their narrations."""
    return (np.array([sentence_bleu4(hy, re) for hy, re in zip(hyps, references)]),
            np.array([hy == re for hy, re in zip(hyps, references)]))

def eval_generators(seed, device):
    """A numpy and a torch generator of an evaluation's own, from a seed (an int or a tuple of ints)."""
    rng = np.random.default_rng(seed)
    return rng, torch.Generator(device=device).manual_seed(int(rng.integers(2 ** 62)))

def by_window_length(exact, lengths, M):
    """Exact match (W,) bool by which quarter of 1..M each window's length (W,) falls in: {"1-8": rate, ...} for
    M = 32. Open-loop (prior) errors grow with the steps imagined; this says how fast."""
    quarter = np.minimum(4 * (np.asarray(lengths) - 1) // M, 3)  # (W,)
    return {f"{q * M // 4 + 1}-{(q + 1) * M // 4}": float(np.mean(exact[quarter == q])) for q in range(4)
            if (quarter == q).any()}

def missed_windows(hyps, references, lengths, at_most=20):
    """The first ``at_most`` windows translated wrong, with their lengths: where the translations go wrong."""
    return [{"narration": re, "translation": hy, "length": int(n)} for hy, re, n in zip(hyps, references, lengths)
            if hy != re][:at_most]

@torch.no_grad()
def evaluate_translation(wm, episodes, narrate, cfg: Config, rng):
    """Translate held-out windows from posterior latents and from prior latents imagined open-loop from the
    window's first posterior state with the window's real actions; compare with the narration.

    episodes: a dict of arrays (B, T, ...) of B whole episodes from reset. Returns a report dict.
    """
    wm.eval()
    batch = to_torch(episodes, wm.encoder.keys, cfg.device)
    feat, _, _ = wm.observe(batch)  # (B, T, F)
    lengths_per_ep = np.full(len(episodes["is_first"]), episodes["is_first"].shape[1])
    windows = sample_windows(lengths_per_ep, cfg.eval_windows, cfg.window, rng)  # (W, 3)
    post_feats, lengths = gather_windows(feat, windows, cfg.window)  # (W, M, F)
    # Imagination: s_hat_0 is the posterior at the window start; a_{start+k} leads to step start+k
    pos = torch.as_tensor(windows[:, 1:2] + np.arange(1, cfg.window), device=cfg.device)  # (W, M-1)
    rows = torch.as_tensor(windows[:, :1], device=cfg.device)  # (W, 1)
    actions = batch["action"][rows, pos.clamp(max=feat.shape[1] - 1)]  # (W, M-1)
    prior_feats, _ = wm.rssm.imagine(*wm.rssm.split(post_feats[:, 0]), cfg.window - 1, actions)  # (W, M, F)
    references = [narrate(episodes["narrator_state"][e, s:s + n]) for e, s, n in windows]
    report = {"windows": len(windows)}
    for name, feats in (("posterior", post_feats), ("prior", prior_feats)):
        hyps = translate(wm, feats, lengths)
        bleu, exact = scores(hyps, references)  # (W,), (W,)
        report[name] = {"exact_match": float(exact.mean()), "bleu4": float(bleu.mean()),
                        "exact_match_by_length": by_window_length(exact, windows[:, 2], cfg.window),
                        "examples": [{"narration": re, "translation": hy}
                                     for hy, re in list(zip(hyps, references))[:5]],
                        "errors": missed_windows(hyps, references, windows[:, 2])}
    wm.train()
    return report

@torch.no_grad()
def evaluate_policy(env, wm, actor, goal_obj, horizon, episodes, seed):
    """Real-environment success (Section 6.1.2): episodes of at most ``horizon`` steps with the policy's sampled
    actions; success as minigrid's own verifier judges it (envs.babyai_verifier): for one clause, facing the goal
    object at some step; for a sequence, facing its objects in order."""
    _, gen = eval_generators(seed, next(wm.parameters()).device)
    successes, belief = 0, PosteriorFilter(wm, gen)
    for _ in range(episodes):
        obs, _ = env.reset()
        belief.reset(obs)
        check, status = envs.babyai_verifier(env, goal_obj), "continue"
        for _ in range(horizon):
            action = int(actor.sample(belief.feat, gen))
            env_step(env, belief, action)
            status = check.verify(action)
            if status != "continue":
                break
        successes += status == "success"
    return successes

@torch.no_grad()
def say_plan(wm, actor, belief, horizon, plan_lengths):
    """What the agent says before acting: ``horizon`` steps imagined from the belief's state with the greedy actor and
    the prior's mode, cut where the model predicts the episode ends (``plan_lengths``), and their translation.
    The mode and the greedy actor are the paper's authors' deterministic evaluation: the one most likely future,
    the same every time from one state (sampling is for the stochastic evaluation, below).
    Returns the plan's actions (a list of up to ``horizon`` ids) and its sentence."""
    feats, actions = wm.rssm.imagine(belief.h, belief.z, horizon, actor.greedy, mode=True)  # (1, L+1, F), (1, L)
    n = int(plan_lengths(wm, feats)[0])  # latent states of the plan, up to its predicted end
    return actions[0, :n - 1].tolist(), translate(wm, feats[:, :n], torch.tensor([n], device=feats.device))[0]

@torch.no_grad()
def evaluate_plans(env, wm, actor, narrate, horizon, plan_lengths, seed, real_end=None, episodes=1, frames=0):
    """Plan translation vs plan execution (supplementary Algorithm 1, research question 1).

    From the posterior of the current real state, say the plan (``say_plan``); execute its actions open-loop in the
    real env and narrate the real states; score sentence BLEU-4; start the next plan from the new real state.
    As in the paper, this repeats "until either the episode actually terminates, or the world model predicts
    the episode terminates": ``plan_lengths(wm, feats)`` says where the model predicts the end (one of the
    plan_lengths_* functions), ``real_end(episode record so far)`` ends the real episode beyond the env's own flags
    (a BabyAI mission ends at its goal). A plan's score compares its translation (up to the predicted end) with the
    narration of its execution; a plan the real episode cuts short, an end the model did not foresee, is scored
    against the narration of the steps that happened: it said more than happened.
    Returns the plans (what was said, what happened, where in which episode; the first ``frames`` plans also
    with the pictures of their execution, ``env.frame()``) and the episodes as records (start_episode's keys).
    """
    rng, gen = eval_generators(seed, next(wm.parameters()).device)
    plans, records, belief = [], [], PosteriorFilter(wm, gen)
    for episode in range(episodes):
        obs, info = env.reset(seed=int(rng.integers(2 ** 31)) if episode == 0 else None)  # later resets go on from it
        belief.reset(obs)
        ep, done = start_episode(obs, info, rewarded=True), False
        while not done:
            actions, sentence = say_plan(wm, actor, belief, horizon, plan_lengths)
            start, shown = len(ep["is_first"]) - 1, [env.frame()] if len(plans) < frames else None
            for action in actions:
                _, done, info = env_step(env, belief, action, ep)
                if shown is not None:
                    shown.append(env.frame())
                done = done or bool(real_end and real_end(ep))
                if done:
                    break
            done = done or len(actions) < horizon
            narration = narrate(np.array(ep["narrator_state"][start:]))
            plans.append({"episode": episode, "start": start, "steps": len(ep["is_first"]) - 1 - start,
                          "plan": sentence, "narration": narration, "bleu4": sentence_bleu4(sentence, narration),
                          **({"frames": shown} if shown is not None else {})})
        records.append(finish_episode(ep))
    return plans, records

def print_plans(plans, note=""):
    """What evaluate_plans found, one plan per two lines: what the agent said, then what happened."""
    print(f"the agent's plan, said before acting  ->  what then happened{' ' + note if note else ''}:")
    for p in plans:
        print(f"  [{p['steps']:2d} steps] {p['plan']}\n             -> {p['narration']}   (BLEU-4 {p['bleu4']:.2f})")

def plan_texts(plans):
    """The plans without their pictures, for JSON."""
    return [{k: v for k, v in p.items() if k != "frames"} for p in plans]

def constant_sentence(narrations):
    """The one sentence a translator that ignores the latents would best say: the narration with the highest mean
    BLEU-4 against all of them (their BLEU medoid). Not simply the most frequent one: BLEU's brevity penalty makes
    a short frequent sentence ("i will stay in place") score low against the longer ones."""
    return max(sorted(set(narrations)), key=lambda c: np.mean([sentence_bleu4(c, n) for n in narrations]))

def achievements_unlocked(record):
    """Names of the Crafter achievements an episode record unlocked."""
    counts = record["narrator_state"][-1, envs.CRAFTER_STATE["achievements"]]  # (22,)
    return [name for name, n in zip(envs.CRAFTER_ACHIEVEMENTS, counts) if n > 0]

def types_picked_up(record):
    """Names of the AI2THOR object types an episode record held at some step (each earned +1 once)."""
    held = np.unique(record["narrator_state"][:, envs.THOR_STATE["held"]]).astype(int)  # numbered from 1, 0: none
    return [envs.THOR_TYPES[i - 1] for i in held if i > 0]

@torch.no_grad()
def evaluate_plan_translation(env, wm, actor, cfg: Config, seed, narrate, unlocked):
    """Research question 1 on Crafter and AI2THOR: the plan evaluator on ``eval_episodes`` episodes of ``horizon``-step
    plans (16 latent states, the paper's); beside it, on the same narrations, the best constant sentence (what a
    translator that ignores the latents scores) and the share of plans narrated exactly so; the evaluation return and
    what it unlocked (``unlocked(record)``: Crafter's achievements, AI2THOR's object types picked up)."""
    plans, records = evaluate_plans(env, wm, actor, narrate, cfg.horizon, plan_lengths_from_continue, seed,
                                    episodes=cfg.eval_episodes)
    narrations = [p["narration"] for p in plans]
    constant = constant_sentence(narrations)
    unlocks = [unlocked(r) for r in records]
    return {"plan_bleu4": float(np.mean([p["bleu4"] for p in plans])),
            "constant_bleu4": float(np.mean([sentence_bleu4(constant, n) for n in narrations])), "constant": constant,
            "constant_share": float(np.mean([n == constant for n in narrations])),
            "exact_match": float(np.mean([p["plan"] == p["narration"] for p in plans])), "plans_scored": len(plans),
            "return": float(np.mean([r["reward"].sum() for r in records])),
            "achievements": float(np.mean([len(u) for u in unlocks])), "unlocked": sorted(set(sum(unlocks, []))),
            "examples": plan_texts(plans[:5])}

evaluate_crafter = functools.partial(evaluate_plan_translation, narrate=narrators.narrate_crafter,
                                     unlocked=achievements_unlocked)
evaluate_thor = functools.partial(evaluate_plan_translation, narrate=narrators.narrate_thor, unlocked=types_picked_up)

def plot_plan_translation(evals, path, title):
    """The paper's Figure 2, for one run: plan BLEU-4 and evaluation return vs env steps."""
    plot_curves(evals, "env_steps", [("BLEU-4", [("plan_bleu4", "o-", "plan translation vs execution"),
                                                 ("constant_bleu4", "k--", "the best constant sentence")], (0, 1)),
                                     ("evaluation return", [("return", "o-", "agent")], None)], path, title)

def plan_summary(final, unlocks="achievements unlocked"):
    return (f"final plan BLEU-4 {final['plan_bleu4']:.2f} (best constant sentence {final['constant_bleu4']:.2f}, "
            f"narrating {100 * final['constant_share']:.0f}% of plans; exact match {100 * final['exact_match']:.0f}%), "
            f"evaluation return {final['return']:.2f}, {unlocks} {final['achievements']:.1f} per episode: "
            f"{', '.join(final['unlocked']) or 'none'}")

# --- The stochastic evaluation (supplementary Algorithm 2, research question 2) --------------------------

def landing_frequencies(readings):
    """Per teleporter the plans use, how often their translations say it led to each region.

    readings: per sentence, its (teleporter, region) uses, or None where the sentence cannot be read.
    Every use of a teleporter is one sample; a sentence that cannot be read counts, for every teleporter the
    readable sentences use, as one more outcome of its own (None), whose true probability is 0; so does a landing
    in a region the teleporter never leads to. Returns {teleporter: {region or None: frequency}}.
    """
    unreadable = sum(r is None for r in readings)
    uses = [use for r in readings if r for use in r]
    frequencies = {}
    for name in envs.TELEPORTERS:
        landed = [region for teleporter, region in uses if teleporter == name]
        if landed:
            total = len(landed) + unreadable
            frequencies[name] = {**{o: landed.count(o) / total for o in set(landed)},
                                 **({None: unreadable / total} if unreadable else {})}
    return frequencies

def tvd_of_frequencies(frequencies):
    """Per teleporter, the total variation distance between landing frequencies and its true probabilities."""
    tvd = {}
    for name, told in frequencies.items():
        true = {narrators.REGION_OF[cell]: p for cell, p in envs.TELEPORTERS[name][2]}
        tvd[name] = 0.5 * sum(abs(told.get(o, 0.0) - true.get(o, 0.0)) for o in set(told) | set(true))
    return tvd

def mean_landing_frequencies(frequencies):
    """[{teleporter: {outcome: frequency}}] -> per teleporter, each outcome's frequency averaged over the entries
    that used the teleporter (0 where one of them never said that outcome)."""
    mean = {}
    for name in envs.TELEPORTERS:
        used = [entry[name] for entry in frequencies if name in entry]
        if used:
            mean[name] = {o: float(np.mean([u.get(o, 0.0) for u in used])) for o in set().union(*used)}
    return mean

def episode_averaged_tvd(episodes):
    """The paper authors' aggregation: the readings of all plans of each episode pooled into landing frequencies,
    those averaged over the episodes that used the teleporter, one TVD per teleporter. episodes: [readings].
    One difference: here a sentence that cannot be read is an outcome of probability 0 for every teleporter
    (``landing_frequencies``); the authors' parser counts only a wrong continuation after a recognised use."""
    return tvd_of_frequencies(mean_landing_frequencies([landing_frequencies(readings) for readings in episodes]))

def perfect_readings(readings, rng):
    """The same teleporter uses with every landing drawn from the true probabilities: what a perfect world
    model and translator would say. Its TVD is the floor that a finite number of plans leaves."""
    def draw(name):
        targets = envs.TELEPORTERS[name][2]
        return narrators.REGION_OF[targets[rng.choice(len(targets), p=[p for _, p in targets])][0]]
    return [[(name, draw(name)) for name, _ in r] for r in readings if r is not None]

def mean_tvd(tvd):
    return float(np.mean(list(tvd.values()))) if tvd else None  # None: no teleporter used

@torch.no_grad()
def sampled_plan_readings(wm, actor, belief, n, horizon, gen):
    """``n`` plans from the belief's state, each from its own posterior sample z_0, with sampled latents and
    the policy's sampled actions, cut where the model predicts their episode ends (what an imagined rollout
    holds after a terminal state was never trained on: the replay starts a new episode there), translated.
    Returns the sentences and where each says the teleporters led."""
    h, z = belief.h.expand(n, -1), wm.rssm.sample(belief.post.expand(n, -1, -1), gen)  # (n, D), (n, S*K)
    feats, _ = wm.rssm.imagine(h, z, horizon, functools.partial(actor.sample, generator=gen), gen)  # (n, L+1, F)
    sentences = translate(wm, feats, plan_lengths_from_continue(wm, feats))
    return sentences, [narrators.read_teleports(s) for s in sentences]

@torch.no_grad()
def evaluate_tvd(env, wm, actor, cfg: Config, seed):
    """The stochastic evaluation and the evaluation return, on the same ``eval_episodes`` episodes.

    From each start state, ``tvd_plans`` sampled plans of ``horizon`` steps are read back; then the agent moves on
    by executing its policy for ``horizon`` steps. ``tvd`` aggregates as the paper's authors do
    (``episode_averaged_tvd``), averaged over the teleporters used; ``floor`` is the same for a perfect model with
    the same teleporter uses (``perfect_readings``), the TVD that a finite number of plans leaves.
    """
    rng, gen = eval_generators(seed, cfg.device)
    belief, episodes, returns = PosteriorFilter(wm, gen), [], []
    for episode in range(cfg.eval_episodes):
        obs, info = env.reset(seed=int(rng.integers(2 ** 31)) if episode == 0 else None)
        belief.reset(obs)
        done, ret, readings = False, 0.0, []
        while not done:
            sentences, plan_readings = sampled_plan_readings(wm, actor, belief, cfg.tvd_plans, cfg.horizon, gen)
            readings += plan_readings
            for _ in range(cfg.horizon):
                reward, done, info = env_step(env, belief, int(actor.sample(belief.feat, gen)))
                ret += reward
                if done:
                    break
        episodes.append(readings)
        returns.append(ret)
    per_teleporter = episode_averaged_tvd(episodes)
    every = sum(episodes, [])
    return {"tvd": mean_tvd(per_teleporter), "per_teleporter": per_teleporter,
            "floor": mean_tvd(episode_averaged_tvd([perfect_readings(r, rng) for r in episodes])),
            "unreadable": sum(r is None for r in every) / max(1, len(every)),
            "return": float(np.mean(returns)), "success": float(np.mean([r > 0 for r in returns])),
            "examples": sentences[:5]}

def plot_tvd(evals, path, title):
    """The paper's Figure 3, for one run."""
    plot_curves(evals, "env_steps", [("TVD", [("tvd", "o-", "TVD (episodes averaged, the authors')"),
                                              ("floor", "k--", "perfect model, same plans")], (0, 1)),
                                     ("evaluation return", [("return", "o-", None)], (-0.05, 1.05))], path, title)

def tvd_summary(final):
    if final["tvd"] is None:
        return f"final TVD: none (no plan used a teleporter), evaluation return {final['return']:.2f}"
    return (f"final TVD {final['tvd']:.3f} (episodes averaged, as the paper's authors; a perfect model with as many "
            f"plans: {final['floor']:.3f}), evaluation return {final['return']:.2f}")


# ==== 10. Experiments: one table row per environment, Algorithm 1 as one loop, the BabyAI phases, main() ====

@dataclass
class EnvSpec:
    """What the method needs of an environment. Online ones train on their task reward (Algorithm 1 with
    acting); the others explore reward-free, then learn language goals (Section 6.1.2, Algorithm 2)."""
    make: Callable  # cfg -> a gymnasium env whose info["narrator_state"] the narrator reads
    narrate: Callable  # narrator states (L, ...) of consecutive steps -> one sentence
    vocab: narrators.Vocab
    obs_pair: tuple  # (Encoder, Decoder) classes of its observations
    run_name: Callable  # cfg -> the default run directory under runs/
    online: bool = False
    evaluate: Callable = None  # online: (eval env, wm, actor, cfg, seed) -> a metric row
    summary: Callable = None  # online: the final metric row -> the last line a run prints
    figure: str = ""  # online: the file of the run's figure, drawn by plot(evaluation rows, path, title)
    plot: Callable = None
    headline: str = ""  # online: the evaluation's main figure, shown on the progress bar

ENVS = {
    "babyai": EnvSpec(make=lambda cfg: envs.make_env("babyai", cfg.layout_seed), narrate=narrators.narrate_babyai,
                      vocab=narrators.BABYAI_VOCAB, obs_pair=(GridEncoder, GridDecoder),
                      run_name=lambda cfg: f"babyai-layout{cfg.layout_seed}"),
    "teleport": EnvSpec(make=lambda cfg: envs.make_env("teleport"), narrate=narrators.narrate_teleport,
                        vocab=narrators.TELEPORT_VOCAB, obs_pair=(GridEncoder, GridDecoder),
                        run_name=lambda cfg: f"teleport{'-detached' * cfg.detach_translator}-seed{cfg.seed}",
                        online=True, evaluate=evaluate_tvd, summary=tvd_summary, figure="tvd.png", plot=plot_tvd,
                        headline="tvd"),
    "crafter": EnvSpec(make=lambda cfg: envs.make_env("crafter", world_seed=cfg.world_seed),
                       narrate=narrators.narrate_crafter, vocab=narrators.CRAFTER_VOCAB,
                       obs_pair=(ConvEncoder, ConvDecoder),
                       run_name=lambda cfg: f"crafter{'-detached' * cfg.detach_translator}-world{cfg.world_seed}"
                                            f"-seed{cfg.seed}",
                       online=True, evaluate=evaluate_crafter, summary=plan_summary, figure="plan_bleu.png",
                       plot=plot_plan_translation, headline="plan_bleu4"),
    "thor": EnvSpec(make=lambda cfg: envs.make_env("thor", thor_executable=cfg.thor_executable),
                    narrate=narrators.narrate_thor, vocab=narrators.THOR_VOCAB, obs_pair=(ConvEncoder, ConvDecoder),
                    run_name=lambda cfg: f"thor{'-detached' * cfg.detach_translator}-seed{cfg.seed}",
                    online=True, evaluate=evaluate_thor,
                    summary=functools.partial(plan_summary, unlocks="object types picked up"),
                    figure="plan_bleu.png", plot=plot_plan_translation, headline="plan_bleu4"),
}
RESUME = "resume.pt"  # the training state a killed run goes on from, removed when the run finishes
REPLAY = "replay.npz"  # a BabyAI world model's replay, beside it: the extrinsic baseline's reward head learns from it

def run_files(spec: EnvSpec):
    """The files of a run directory (final checkpoint, metric lines, figure) and the settings it must match."""
    return (dict(checkpoint="somniloquy.pt", metrics="metrics.jsonl", figure=spec.figure, keys=ONLINE_KEYS)
            if spec.online
            else dict(checkpoint="world_model.pt", metrics="wm_metrics.jsonl", figure="wm_losses.png",
                      keys=WORLD_MODEL_KEYS))

def make_world_model(spec: EnvSpec, env, cfg: Config):
    return WorldModel(spec.obs_pair, env.observation_space, env.action_space.n, spec.vocab, cfg).to(cfg.device)

class Run:
    """What Algorithm 1 trains and keeps: world model + translator, its optimiser, the actor-critic (online), the
    replay, the counters and the generators; fresh, with line 3's random data, or restored from the resume state
    of an interrupted run."""

    def __init__(self, cfg: Config, spec: EnvSpec, run_dir, state=None):
        self.cfg, self.spec, self.run_dir, self.keys = cfg, spec, run_dir, run_files(spec)["keys"]
        self.env, self.eval_env = spec.make(cfg), spec.make(cfg)  # evaluation plays its own env
        os.makedirs(run_dir, exist_ok=True)  # only once the envs exist: a simulator that cannot start leaves nothing
        self.wm = make_world_model(spec, self.env, cfg)
        self.ac = ActorCritic(self.wm.feat_size, self.wm.actions, cfg).to(cfg.device) if spec.online else None
        self.opt = torch.optim.Adam(self.wm.parameters(), lr=cfg.wm_lr, eps=1e-8, fused=True)  # fused: one kernel
        self.rng, self.replay = np.random.default_rng(cfg.seed), Replay()
        self.log = MetricLog(os.path.join(run_dir, run_files(spec)["metrics"]))
        self.total = cfg.env_steps // cfg.train_every - cfg.prefill // cfg.train_every if spec.online else cfg.updates
        if state is None:  # line 3 with a uniform-random policy: the online prefill, or BabyAI's whole data
            t0, steps = time.time(), cfg.prefill if spec.online else cfg.explore_steps
            self.env.reset(seed=cfg.seed)  # seeds the env's own generator (teleports); later resets go on
            for ep in explore(self.env, steps, self.rng, spec.online, "prefill" if spec.online else "explore"):
                self.replay.add_episode(ep)
            self.step, self.updates, self.returns, self.explore_s, self.train_s = steps, 0, [], time.time() - t0, 0.0
            if not spec.online:
                save_atomic(self.replay.flat, os.path.join(run_dir, REPLAY))
        else:
            self.restore(state)
        self.belief, self.episode = PosteriorFilter(self.wm), None
        if spec.online:
            self.new_episode(*self.env.reset())

    def restore(self, state):
        self.wm.load_state_dict(state["state_dict"]), self.opt.load_state_dict(state["opt"])
        self.log.restore(state["rows"])
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"].cpu())
        if state["cuda_rng"]:
            torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda_rng"]])
        for ep in (state["replay"], state["episode"]):  # the episode in progress was cut where it stopped
            if ep is not None:
                self.replay.add_episode({k: v.cpu().numpy() if torch.is_tensor(v) else v for k, v in ep.items()})
        for key in ("step", "updates", "returns", "explore_s", "train_s"):
            setattr(self, key, state[key])
        if self.ac is not None:
            self.ac.load_training_state(state["ac"])
            self.env.reset(seed=self.cfg.seed + 1_000_003 * self.step)  # a new episode, outcomes seeded from here

    def new_episode(self, obs, info):
        self.belief.reset(obs)
        self.episode, self.episode_return = start_episode(obs, info, rewarded=self.spec.online), 0.0

    def end_episode(self):
        self.replay.add_episode(finish_episode(self.episode))  # line 7: whole episodes enter the replay
        self.returns.append(self.episode_return)
        self.new_episode(*self.env.reset())

    def evaluate(self):
        self.wm.eval()  # no translator dropout while evaluating
        row = self.spec.evaluate(self.eval_env, self.wm, self.ac.actor, self.cfg, seed=(self.cfg.seed, 1, self.step))
        self.wm.train()
        return row

    def checkpoint(self):
        ac = {"ac": self.ac.training_state()} if self.ac else {}
        save_atomic(saved_model(self.cfg, self.keys, self.wm, opt=self.opt.state_dict(), rows=self.log.rows,
                                numpy_rng=self.rng.bit_generator.state, torch_rng=torch.get_rng_state(),
                                cuda_rng=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
                                replay=as_tensors(self.replay.flat), episode=self.episode and finish_episode(
                                    self.episode), step=self.step, updates=self.updates, returns=self.returns,
                                explore_s=self.explore_s, train_s=self.train_s, **ac),
                    os.path.join(self.run_dir, RESUME))

def train(cfg: Config, spec: EnvSpec, run_dir, state=None):
    """Algorithm 1 for every environment. After the random data of ``Run``, online environments act one env
    step at a time with the current policy (lines 2-8) and update every ``train_every`` steps; BabyAI never
    acts (Section 6.1.2) and only updates. An update trains world model + translator (lines 9-20), online
    also the actor-critic; online, every ``eval_steps`` env steps the environment's evaluation.
    Returns the model, its final checkpoint and the checkpoint's path."""
    run = Run(cfg, spec, run_dir, state)
    start = time.time() - run.train_s
    bar = tqdm(total=run.total, initial=run.updates, desc="online" if spec.online else "world model", unit="upd",
               dynamic_ncols=True)
    while run.updates < run.total:
        if spec.online:  # lines 3-7: act from the posterior of the real state, store the transition
            with torch.no_grad():
                action = int(run.ac.actor.sample(run.belief.feat))
            reward, done, _ = env_step(run.env, run.belief, action, run.episode)
            run.step, run.episode_return = run.step + 1, run.episode_return + reward
            if done:
                run.end_episode()
        due = not spec.online or run.step % cfg.train_every == 0
        if due:  # lines 9-20; online, then the actor-critic in imagination from the batch's posterior states
            run.updates += 1
            metrics, feat, is_terminal = train_step(run.wm, run.opt, run.replay, spec.narrate, cfg, run.rng)
            if spec.online:
                metrics.update(actor_critic_from_replay(run.wm, run.ac, feat, is_terminal, cfg.horizon))
                metrics["train_return"] = float(np.mean(run.returns[-20:])) if run.returns else None
            bar.update(1)
            if run.updates % cfg.log_every == 0 or run.updates == run.total:
                row = run.log.write({"env_steps": run.step, "updates": run.updates, **metrics,
                                     "time_s": time.time() - start})
                bar.set_postfix(pred=row["loss/pred"], trans=row["loss/trans"])
        if spec.online and (run.step % cfg.eval_steps == 0 or run.updates == run.total):
            row = run.log.write({"env_steps": run.step, "updates": run.updates, **run.evaluate(),
                                 "time_s": time.time() - start})
            bar.set_postfix({spec.headline: row[spec.headline], "return": row["return"]})
        if due and run.updates % cfg.checkpoint_every == 0 and run.updates < run.total:
            run.train_s = time.time() - start
            run.checkpoint()
    bar.close()
    return finish_training(run, start)

def finish_training(run: Run, start):
    """The run's figure, then its final checkpoint (the resume state has served): the model, checkpoint, path."""
    cfg, spec, files = run.cfg, run.spec, run_files(run.spec)
    evals = [r for r in run.log.rows if "return" in r]
    if spec.online:
        spec.plot(evals, os.path.join(run.run_dir, files["figure"]),
                  f"translation gradients {'detached' if cfg.detach_translator else 'on'}")
    else:
        losses = [(k, [(k, "-", None)], None) for k in run.log.rows[0] if k.startswith("loss/")]
        plot_curves(run.log.rows, "updates", losses, os.path.join(run.run_dir, files["figure"]))
    train_s = time.time() - start
    ckpt = saved_model(cfg, files["keys"], run.wm, run.ac, history=evals,
                       timing={"explore_s": round(run.explore_s, 1), "train_s": round(train_s, 1),
                               "updates_per_s": round(run.total / train_s, 2)})
    path = os.path.join(run.run_dir, files["checkpoint"])
    save_final(ckpt, path)  # before any report, which a rerun redoes
    print(f"saved {path}; random data {run.explore_s:.0f} s, training {train_s:.0f} s")
    return run.wm, ckpt, path

def world_model_report(cfg: Config, spec: EnvSpec, wm, ckpt, path):
    """How well the reward-free world model translates held-out windows (measured once, kept in the checkpoint)."""
    if "report" not in ckpt:
        env, heldout_rng = spec.make(cfg), np.random.default_rng(cfg.seed + 10_000)  # other actions than training's
        episodes = [ep for ep in explore(env, cfg.heldout_episodes * env.max_steps, heldout_rng, rewarded=False,
                                         desc="held-out")
                    if len(ep["is_first"]) == env.max_steps + 1]
        heldout = {k: np.stack([ep[k] for ep in episodes]) for k in episodes[0]}  # (B, T, ...)
        ckpt["report"] = {**evaluate_translation(wm, heldout, spec.narrate, cfg, heldout_rng), **ckpt["timing"]}
        save_atomic(ckpt, path)
        write_json(ckpt["report"], os.path.join(os.path.dirname(path), "wm_report.json"))
    report = ckpt["report"]
    kinds = (("posterior", "posterior latents"), ("prior", "imagined latents (open loop)"))
    for name, _ in kinds:
        for ex in report[name]["examples"][:2]:
            print(f"  [{name}] narration:   {ex['narration']}\n  [{name}] translation: {ex['translation']}")
    for name, what in kinds:
        lengths = ", ".join(f"{k}: {100 * v:.0f}%" for k, v in report[name].get("exact_match_by_length", {}).items())
        print(f"translation exact match {100 * report[name]['exact_match']:.1f}%, BLEU-4 {report[name]['bleu4']:.2f} "
              f"on {report['windows']} held-out windows, {what}" + (f" (by window length {lengths})" * bool(lengths)))

def goal_reward(cfg: Config, wm, goal_obj, wm_path, rng):
    """The reward function (wm, feats, goal_ids) -> reward, cont that ``--reward`` names."""
    if cfg.reward != "extrinsic":
        return {"translation": translation_reward, "naive": naive_reward}[cfg.reward]
    replay_path = os.path.join(os.path.dirname(wm_path), REPLAY)
    head, rate = train_extrinsic_reward(wm, dict(np.load(replay_path)), goal_obj, cfg, rng)
    print(f"extrinsic reward head trained on {replay_path} (goal test true on {100 * rate:.2f}% of steps)")
    return functools.partial(extrinsic_reward, head)

def goal_reached(episode, goal_obj):
    """Whether an episode so far (start_episode's record) has just done the goal: where the plan evaluator stops."""
    return bool(envs.babyai_goal_reached(np.array(episode["narrator_state"]), goal_obj)[-1])

def policy_phase(wm, cfg: Config, spec: EnvSpec, goal_obj, wm_path):
    """Section 6.1.2, second half (Algorithm 2): a fresh actor-critic for one goal, trained only inside the
    frozen world model, evaluated in the real environment every ``eval_every`` updates."""
    out_dir = os.path.join(os.path.dirname(wm_path), f"policy-{cfg.goal.replace(' ', '_')}-{cfg.reward}")
    os.makedirs(out_dir, exist_ok=True)
    goal_ids = goal_word_ids(wm.vocab, goal_obj, cfg.device)
    torch.manual_seed(cfg.seed)  # the same policy whether the world model was trained in this process or reused
    reward_fn = goal_reward(cfg, wm, goal_obj, wm_path, np.random.default_rng(cfg.seed))
    ac = ActorCritic(wm.feat_size, wm.actions, cfg).to(cfg.device)
    env, eval_env = spec.make(cfg), spec.make(cfg)  # evaluation plays its own env
    obs0, _ = env.reset()
    log, start = MetricLog(os.path.join(out_dir, "policy_metrics.jsonl")), time.time()
    bar = tqdm(range(1, cfg.policy_updates + 1), desc=f"policy ({cfg.reward})", unit="upd", dynamic_ncols=True)
    for update in bar:
        h, z = start_state(wm, obs0, cfg.imag_batch)  # (B, D), (B, S*K)
        feats, actions = wm.rssm.imagine(h, z, cfg.horizon, ac.actor.sample)  # (B, L+1, F), (B, L)   line 3
        reward, cont = reward_fn(wm, feats, goal_ids)  # (B, L+1) each                                 lines 4-13
        row = {"update": update, "modelled_success": float((reward > 0.5).any(1).float().mean()),  # Figure 4
               **ac.update(feats, actions, reward, cont)}  # line 14
        if update % cfg.eval_every == 0 or update == cfg.policy_updates:
            row["real_success"] = evaluate_policy(eval_env, wm, ac.actor, goal_obj, cfg.horizon, cfg.eval_episodes,
                                                  seed=(cfg.seed, 1, update))
            bar.set_postfix(modelled=row["modelled_success"], real=f"{row['real_success']}/{cfg.eval_episodes}")
        log.write({**row, "time_s": time.time() - start})
    plot_curves(log.rows, "update", [("success rate", [("modelled_success", "-", "modelled"), ("real_success", "o-",
                "real")], (-0.05, 1.05))], os.path.join(out_dir, "success.png"), f"{cfg.goal} ({cfg.reward})",
                scale={"real_success": cfg.eval_episodes})
    plans, _ = evaluate_plans(eval_env, wm, ac.actor, spec.narrate, cfg.horizon,
                              functools.partial(plan_lengths_from_goal, goal_ids=goal_ids), seed=(cfg.seed, 2),
                              real_end=functools.partial(goal_reached, goal_obj=goal_obj), frames=4)
    plot_plans(plans, os.path.join(out_dir, "plans.png"), f"{cfg.goal}: what the agent said before acting")
    real = log.rows[-1]["real_success"]
    report = {"goal": cfg.goal, "reward": cfg.reward, "real_success": real, "episodes": cfg.eval_episodes,
              "first_full_success_update": next((r["update"] for r in log.rows
                                                 if r.get("real_success") == cfg.eval_episodes), None),
              "plan_bleu4": float(np.mean([p["bleu4"] for p in plans])), "plans": plan_texts(plans),
              "policy_s": round(time.time() - start, 1)}
    every_setting = [f.name for f in dataclasses.fields(Config)]
    save_atomic(saved_model(cfg, every_setting, actor_critic=ac), os.path.join(out_dir, "policy.pt"))
    write_json(report, os.path.join(out_dir, "report.json"))
    print_plans(plans)
    print(f"plan-translation BLEU-4 {report['plan_bleu4']:.2f}; policy, metrics and success.png in {out_dir}")
    print(f"real success {real}/{cfg.eval_episodes}")
    return report

def online_report(cfg: Config, spec: EnvSpec, wm, ckpt, path, trained):
    """The environment's final evaluation (that of training, or, for a reused run, rerun from the same seed: other
    evaluation flags may apply), a few plans in words and pictures (plans.png), the summary line."""
    env, run_dir = spec.make(cfg), os.path.dirname(path)
    actor = Actor(wm.feat_size, wm.actions, cfg.hidden).to(cfg.device)
    actor.load_state_dict(ckpt["actor"])
    final = ckpt["history"][-1]
    if not trained:
        final = spec.evaluate(env, wm, actor, cfg, seed=(cfg.seed, 1, final["env_steps"]))
    plans, _ = evaluate_plans(env, wm, actor, spec.narrate, cfg.horizon, plan_lengths_from_continue, seed=(cfg.seed, 2),
                              episodes=min(3, cfg.eval_episodes), frames=4)  # no more episodes than an evaluation's
    plot_plans(plans, os.path.join(run_dir, "plans.png"), "what the agent said before acting, and what then happened")
    scored = "plan_bleu4" in final  # deterministic: the evaluation scored its plans; stochastic: only informative
    report = {"plan_bleu4": float(np.mean([p["bleu4"] for p in plans])), **final, "example_plans": plan_texts(plans)}
    write_json(report, os.path.join(run_dir, "report.json"))
    print_plans(plans[:4], "" if scored else "(stochastic: they may differ)")
    if not scored:
        print(f"plan-translation BLEU-4 {report['plan_bleu4']:.2f} (informative: outcomes are random)")
    print(f"report.json, metrics.jsonl, {spec.figure} and plans.png in {run_dir}")
    print(spec.summary(final))

def check_goal(cfg: Config, spec: EnvSpec):
    """The goal normalised to the narrator's words, or a one-line error: which clause is wrong, what is on offer."""
    offered = narrators.babyai_goals(spec.make(cfg).objects())
    goal = narrators.normalise(cfg.goal)
    clauses = narrators.goal_clauses(goal)  # people write "..., then ...": the comma goes with the punctuation
    wrong = [i for i, clause in enumerate(clauses) if clause not in offered]
    if not goal:
        problem = "--goal is empty"
    elif len(clauses) > 3:
        problem = f"--goal has {len(clauses)} clauses; a sequence has two or three, joined by 'then'"
    elif wrong:
        which = f"clause {wrong[0] + 1} of {len(clauses)}: " if len(clauses) > 1 else ""
        problem = f"{which}the narrator can never say {clauses[wrong[0]]!r} in layout {cfg.layout_seed}"
    elif len(set(clauses)) < len(clauses):
        twice = next(c for c in clauses if clauses.count(c) > 1)
        problem = f"--goal says {twice!r} twice; the narrator names each object once, so a sequence visits each once"
    else:
        return " then ".join(clauses), None
    return None, f"error: {problem}; this layout offers: {', '.join(offered)}"

def interrupted(signum, frame):
    raise KeyboardInterrupt  # SIGTERM ends a run the way Ctrl-C does

def main(argv=None):
    cfg = parse_config(argv)
    spec = ENVS[cfg.env]
    if cfg.goal is not None:  # refuse a goal the narrator can never say before anything is trained or written
        goal, error = check_goal(cfg, spec)
        if error:
            print(error, file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, goal=goal)
    if cfg.world_model and not os.path.isfile(cfg.world_model):
        print(f"error: --world-model {cfg.world_model!r} is not a file", file=sys.stderr)
        return 2
    run_dir = cfg.run_dir or os.path.join("runs", spec.run_name(cfg))
    torch.manual_seed(cfg.seed)
    signal.signal(signal.SIGTERM, interrupted)
    try:
        files = run_files(spec)
        found, path = find_run(cfg, run_dir, files["checkpoint"], files["keys"])
        replay = os.path.join(os.path.dirname(path), REPLAY) if found == "finished" else None
        if replay and cfg.goal is not None and cfg.reward == "extrinsic" and not os.path.isfile(replay):
            print(f"error: --reward extrinsic trains its reward head on the replay beside the world model, {replay}, "
                  "which is missing", file=sys.stderr)
            return 2
        if found == "finished":
            wm, ckpt, cfg = load_world_model(path, cfg, spec, adopt=bool(cfg.world_model), keys=files["keys"])
            print(f"reusing {'the trained run' if spec.online else 'the world model'} in {path}"
                  + ("" if cfg.world_model else " (pass --retrain to train anew)"))
        else:
            wm, ckpt, path = train(cfg, spec, run_dir, path if found == "resume" else None)
        wm.eval().requires_grad_(False)
        if spec.online:
            online_report(cfg, spec, wm, ckpt, path, trained=found != "finished")
        else:
            world_model_report(cfg, spec, wm, ckpt, path)
            if cfg.goal is not None:
                policy_phase(wm, cfg, spec, narrators.parse_babyai_goal(cfg.goal), path)
    except (CheckpointMismatch, envs.SimulatorUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        resume = os.path.join(run_dir, RESUME)
        print("\ninterrupted: " + (f"the last checkpoint is {resume}; the same command goes on from it"
                                   if os.path.exists(resume) else "no checkpoint was written yet"), file=sys.stderr)
        return 130
    return 0


# ==== 11. Plumbing: metric rows, plots, checkpoints ====================================================

class MetricLog:
    """Metric rows, each written as one JSON line of ``path`` at once (tensors and floats rounded)."""

    def __init__(self, path):
        self.path, self.rows = path, []
        open(path, "w").close()

    def write(self, row):
        row = {k: round(float(v.detach() if torch.is_tensor(v) else v), 5) if isinstance(v, (float, torch.Tensor))
               else v for k, v in row.items()}
        self.rows.append(row)
        with open(self.path, "a") as file:
            file.write(json.dumps(row) + "\n")
        return row

    def restore(self, rows):
        """The rows of a checkpoint: later ones, written after it, are dropped."""
        self.rows = list(rows)
        with open(self.path, "w") as file:
            file.writelines(json.dumps(r) + "\n" for r in self.rows)

def write_json(obj, path):
    with open(path, "w") as file:
        json.dump(obj, file, indent=2)

def pyplot():
    import matplotlib  # imported when a figure is drawn: a run that draws none starts faster
    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt
    return plt

def save_figure(fig, path, title, dpi):
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)

def plot_curves(rows, x, panels, path, title="", scale=None):
    """One figure, a panel per (y label, [(metric, line style, legend label), ...], y limits or None), each
    metric against ``x`` over the rows that hold it; ``scale`` divides a metric (counts -> rates)."""
    fig, axes = pyplot().subplots(1, len(panels), figsize=(4.5 * len(panels), 3.2), squeeze=False)
    for ax, (label, lines, ylim) in zip(axes[0], panels):
        for key, style, legend in lines:
            divide = (scale or {}).get(key, 1)
            scaled = [(r[x], np.nan if r[key] is None else r[key] / divide) for r in rows if key in r]
            if scaled:
                ax.plot(*zip(*scaled), style, label=legend)
        ax.set_xlabel(x.replace("_", " ")), ax.set_ylabel(label)
        if ylim:
            ax.set_ylim(*ylim)
        if any(legend for _, _, legend in lines):
            ax.legend(fontsize=7)
    save_figure(fig, path, title, dpi=100)

def plot_plans(plans, path, title, rows=4):
    """What the agent says before it acts: for the first plans that hold pictures, the frames of the plan's
    execution in a row, the translation of the plan above them and the narration of the execution below."""
    shown = [p for p in plans if "frames" in p][:rows]
    if not shown:
        return
    fig, axes = pyplot().subplots(len(shown), 1, figsize=(16, 2.2 * len(shown)), squeeze=False)
    for ax, p in zip(axes[:, 0], shown):
        ax.imshow(np.concatenate(p["frames"], 1))  # (H, n*W, 3): s_0 .. s_n side by side
        ax.set_xticks([]), ax.set_yticks([])
        ax.set_title(textwrap.shorten(f"said: {p['plan']}", 190), fontsize=9, loc="left")
        ax.set_xlabel(textwrap.shorten(f"happened: {p['narration']}   (BLEU-4 {p['bleu4']:.2f})", 190), fontsize=9,
                      loc="left")
    save_figure(fig, path, title, dpi=80)

class CheckpointMismatch(Exception):
    pass

def save_atomic(obj, path):
    """A checkpoint (or, for a .npz path, a dict of arrays, compressed) is written whole or not at all: a run killed
    while saving keeps the previous one."""
    try:
        with open(path + ".tmp", "wb") as file:  # numpy adds no .npz to an open file's name
            np.savez_compressed(file, **obj) if path.endswith(".npz") else torch.save(obj, file)
        os.replace(path + ".tmp", path)
    finally:
        if os.path.exists(path + ".tmp"):
            os.remove(path + ".tmp")

def saved_model(cfg: Config, keys, wm=None, actor_critic=None, **extra):
    """The one format of what a run saves: the settings it must match (``keys``), the weights of the world model
    and translator and of the actor-critic where given, and anything else the run keeps (``extra``). A world model,
    an online run and a policy are saved so; the resume state of an interrupted run adds its training state."""
    return {"settings": {k: getattr(cfg, k) for k in keys},
            **({"state_dict": wm.state_dict(), "vocab": wm.vocab.words} if wm is not None else {}),
            **({"actor": actor_critic.actor.state_dict(), "critic": actor_critic.critic.state_dict()}
               if actor_critic is not None else {}), **extra}

def as_tensors(arrays):
    """numpy arrays as tensors sharing their memory: torch.save writes a tensor's bytes straight into the file, while a
    pickled array is first copied in memory, several times over (gigabytes for a Crafter replay)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}

def save_final(ckpt, path):
    """The finished model; the resume state beside it has served its purpose."""
    save_atomic(ckpt, path)
    if os.path.exists(os.path.join(os.path.dirname(path), RESUME)):
        os.remove(os.path.join(os.path.dirname(path), RESUME))

def read_checkpoint(path, device):
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
        ckpt["settings"]
    except Exception as e:  # not a checkpoint of ours: say so instead of a traceback
        raise CheckpointMismatch(f"{path} is not a Somniloquy checkpoint ({type(e).__name__})") from None
    return ckpt

# A checkpoint saved before a setting existed was trained as the code then behaved: that is the setting's Config
# default, so a default changed later goes in ENV_DEFAULTS or PAPER_SCALE, never into the Config field itself.
DEFAULTS = {f.name: f.default for f in dataclasses.fields(Config)}

def settings_diff(saved, cfg: Config, keys):
    """The settings a checkpoint differs in; one saved before a setting existed was trained with its default."""
    return [f"--{k.replace('_', '-')} {saved.get(k, DEFAULTS[k])!r} (asked {getattr(cfg, k)!r})" for k in keys
            if saved.get(k, DEFAULTS[k]) != getattr(cfg, k)]

def load_world_model(path, cfg: Config, spec: EnvSpec, adopt=False, keys=WORLD_MODEL_KEYS):
    """Load a finished model. One trained with other settings (``keys``) is refused, unless ``adopt`` (an
    explicitly named checkpoint): then its settings replace cfg's, and only another environment or layout is
    refused. Returns the model, the checkpoint and the config in force."""
    ckpt = read_checkpoint(path, cfg.device)
    diff = settings_diff(ckpt["settings"], cfg, ("env", "layout_seed", "world_seed") if adopt else keys)
    if diff:
        raise CheckpointMismatch(f"{path} was trained with other settings: " + ", ".join(diff)
                                 + ("" if adopt else ". Pass --retrain to replace it or --run-dir to keep both."))
    known = {f.name for f in dataclasses.fields(Config)}  # an older checkpoint may hold settings since renamed
    cfg = dataclasses.replace(cfg, **{k: v for k, v in ckpt["settings"].items() if k in known})
    wm = make_world_model(spec, spec.make(cfg), cfg)
    wm.load_state_dict(ckpt["state_dict"])
    return wm, ckpt, cfg

def find_run(cfg: Config, run_dir, final_name, keys):
    """What a run directory holds for this command: ("finished", path) a finished model to reuse (or the one
    --world-model names), ("resume", state) the checkpoint of an interrupted run with the same settings to go
    on from, or ("fresh", None)."""
    if cfg.world_model:
        return "finished", cfg.world_model
    resume = os.path.join(run_dir, RESUME)
    if os.path.exists(resume):
        try:
            state = read_checkpoint(resume, cfg.device)
            diff = settings_diff(state["settings"], cfg, keys) or (
                [] if "state_dict" in state else ["it was written by an older version of somniloquy.py"])
        except CheckpointMismatch as e:
            state, diff = None, [str(e)]
        if not diff:
            print(f"going on from the checkpoint of an interrupted run, {resume}")
            return "resume", state
        if not cfg.retrain:
            raise CheckpointMismatch(f"{resume} (an interrupted run) has other settings: " + ", ".join(diff)
                                     + ". Pass --retrain to start anew or --run-dir to keep both.")
        os.remove(resume)  # --retrain gives up the interrupted run
    final = os.path.join(run_dir, final_name)
    return ("finished", final) if os.path.exists(final) and not cfg.retrain else ("fresh", None)


# ==== 12. Beyond the paper: a mixture prior for coherent stochastic outcomes ===============================
# DreamerV3's prior draws its S latent groups independently given h. Where the next state is random and an outcome
# is spread over several groups (a teleporter that lands in one of three rooms), an independent draw mixes groups of
# different outcomes: a "chimera", a state that is no landing at all, which the translator then has to read. On the
# stochastic teleporter, one imagined step in front of a teleporter, 0.2% of the factorised prior's samples were
# typical of a true landing, against 88% for a mixture of 4 components (benchmark/results/README.md). The mixture
# draws an outcome component c ~ p(c | h) first, then the S groups given h and c, so every sample is one coherent
# outcome. ``--prior-components C`` (C > 1) selects it; nothing else in the file changes.

class MixturePriorRSSM(RSSM):
    """RSSM with the prior p(z' | h) = sum_c p(c | h) prod_s p_c(z'_s | h): C weights and C sets of group logits."""

    def __init__(self, *args, components=4, **kwargs):
        self.C = components  # read by prior_size() while RSSM.__init__ builds the prior net
        super().__init__(*args, **kwargs)

    def prior_size(self):
        return self.C + self.C * self.S * self.K  # log-weights of the C components, then each one's group logits

    def log_weights(self, out):
        return unimix_log_probs(out[..., :self.C].float(), self.unimix)  # (..., C): mixed as a latent group is

    def prior(self, h):
        """Log-weights (..., C) of the components and each one's log-probabilities (..., C, S, K)."""
        out = self.prior_net(h)  # (..., C + C*S*K)
        groups = self.log_probs(out[..., self.C:]).unflatten(-2, (self.C, self.S))  # (..., C, S, K)
        return self.log_weights(out), groups

    def sample_prior(self, h, generator=None):
        """A component c ~ p(c | h), then its groups; only the drawn component is normalised, so imagination, which
        draws thousands of states, pays for one softmax, not C."""
        out = self.prior_net(h)  # (..., C + C*S*K)
        c = categorical(self.log_weights(out).exp(), generator)  # (..., 1)
        logits = out[..., self.C:].unflatten(-1, (self.C, -1))  # (..., C, S*K)
        chosen = logits.gather(-2, c[..., None].expand(*c.shape, logits.shape[-1]))[..., 0, :]  # (..., S*K)
        return self.sample(self.log_probs(chosen), generator)

    def prior_mode(self, h):
        """The most probable component's most probable groups, one-hot: (..., D) -> (..., S*K)."""
        log_weights, groups = self.prior(h)  # (..., C), (..., C, S, K)
        c = log_weights.argmax(-1)[..., None, None, None]  # (..., 1, 1, 1)
        best = torch.take_along_dim(groups, c, dim=-3)[..., 0, :, :]  # (..., S, K)
        return F.one_hot(best.argmax(-1), self.K).float().flatten(-2)  # (..., S*K)

    @staticmethod
    def kl(post, log_weights, prior):
        """KL(q || sum_c w_c p_c) <= -log sum_c w_c exp(-KL(q || p_c)), the variational bound at its tightest
        responsibilities (exact for one component): post (..., S, K), log_weights (..., C), prior (..., C, S, K)."""
        kl = kl_categorical(post[..., None, :, :], prior)  # (..., C)
        return -torch.logsumexp(log_weights - kl, -1)  # (...)

    def kl_losses(self, post, h, free_bits):
        """RSSM.kl_losses with the mixture's KL bound in place of the factorised KL."""
        log_weights, prior = self.prior(h)  # (B, T, C), (B, T, C, S, K)
        dyn = self.kl(post.detach(), log_weights, prior).clamp(min=free_bits)  # (B, T)
        rep = self.kl(post, log_weights.detach(), prior.detach()).clamp(min=free_bits)  # (B, T)
        return dyn.mean(), rep.mean()


if __name__ == "__main__":
    sys.exit(main())
