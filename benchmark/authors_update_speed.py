"""Times one world-model + translator update of the paper authors' own code (github.com/m-barker/somniloquy-dreamer-v3,
a fork of NM512/dreamerv3-torch) on Crafter-sized inputs, on CPU. Prints one JSON line (the last line of stdout).

What is timed: ``models.WorldModel._train(data)``, the function their ``Dreamer._train`` (somniloquy.py) calls first on
every replay batch. In their code the translator is a head of the world model (``heads["language"]``, a
``networks.TransformerEncoderDecoder``), so this one call does, in order: preprocess; ConvEncoder; RSSM.observe; KL;
decoder / reward / cont heads; ground-truth narrations made inside the update by ``tools.generate_batch_narrations``
(their ``narration.crafter_narrator.CrafterNarrator`` on each 16-step window of the raw Crafter ``semantic`` /
``inventory`` / ``achievements`` info, tokenised with vocab/crafter.json and padded to ``dec_max_length``);
``tools.batchify_translator_input`` (latent windows); translator forward; ``tools.narration_loss``; one backward of
mean(world-model loss) + translation loss; grad clip; Adam step (``tools.Optimizer``). Not timed: the actor-critic
update (``ImagBehavior._train``) that ``Dreamer._train`` runs afterwards, and the replay sampling.

Set-up: their configs.yaml, presets ``defaults`` + ``crafter-language-small`` merged as their ``setup_args`` does
(CNN depth 32, deter 256, hidden 128, 32 x 48 stochastic, units 128; translator d_model 128, 1 head, 1 encoder and
1 decoder block, feed-forward 128; 16-step windows, 150-token padded narrations; language_grads true), with
device "cpu" and num_actions 17. Their ``torch.compile`` wrap is left out: it only compiles ``forward``, never
``_train``. The batch is synthetic but laid out like a batch from their replay (``tools.from_generator``): 16 x 64
random uint8 64x64x3 images, one-hot random actions over 17, rewards, is_first only at t=0, is_terminal zeros, and
for the narrator random 7x9 local semantic grids and inventory / achievement dicts that drift over time (wood and
saplings collected, food and drink falling), so that the narrations are real CrafterNarrator sentences.

Run, from the repository root, with a Python that has their requirements (torch, numpy, ruamel.yaml at their pinned
0.17.4: later releases removed the ``safe_load`` that their setup_args and load_config below call; tensorboard, wandb,
torcheval), e.g.
    git clone https://github.com/m-barker/somniloquy-dreamer-v3 /tmp/authors   # commit f208f11 was timed
    python3 -m venv /tmp/authors-venv
    /tmp/authors-venv/bin/pip install torch==2.13.0 numpy ruamel.yaml==0.17.4 tensorboard wandb torcheval
    /tmp/authors-venv/bin/python benchmark/authors_update_speed.py --authors-repo /tmp/authors --repeats 25 --warmup 3
"""

import argparse
import json
import os
import sys
import time
import types

import numpy as np

B, T, ACTIONS = 16, 64, 17
INVENTORY = ["health", "food", "drink", "energy", "sapling", "wood", "stone", "coal", "iron", "diamond",
             "wood_pickaxe", "stone_pickaxe", "iron_pickaxe", "wood_sword", "stone_sword", "iron_sword"]
ACHIEVEMENTS = ["collect_coal", "collect_diamond", "collect_drink", "collect_iron", "collect_sapling", "collect_stone",
                "collect_wood", "defeat_skeleton", "defeat_zombie", "eat_cow", "eat_plant", "make_iron_pickaxe",
                "make_iron_sword", "make_stone_pickaxe", "make_stone_sword", "make_wood_pickaxe", "make_wood_sword",
                "place_furnace", "place_plant", "place_stone", "place_table", "wake_up"]


def load_config(repo, preset):
    """Their setup_args (somniloquy.py) without argparse: defaults, then the preset, merged recursively."""
    import ruamel.yaml as yaml
    import tools
    configs = yaml.safe_load(open(os.path.join(repo, "configs.yaml")).read())

    def update(base, new):
        for k, v in new.items():
            if isinstance(v, dict) and k in base:
                update(base[k], v)
            else:
                base[k] = v
    merged = {}
    for name in ("defaults", preset):
        update(merged, configs[name])
    config = types.SimpleNamespace(**{k: tools.args_type(v)(v) for k, v in merged.items()})
    config.device, config.num_actions, config.compile = "cpu", ACTIONS, False
    config.vocab_path = os.path.join(repo, config.vocab_path)
    return config


def synthetic_batch(rng):
    """One replay batch as their from_generator yields it (numpy arrays, dicts for the narrator's info keys)."""
    semantic = rng.choice([1, 2, 3, 4, 5, 6, 14], size=(B, T, 7, 9), p=[.05, .5, .1, .1, .1, .13, .02])
    semantic[:, :, 3, 4] = 13  # the player
    inventory, achievements = np.empty((B, T), object), np.empty((B, T), object)
    for b in range(B):
        inv = dict.fromkeys(INVENTORY, 0)
        inv.update(health=9, food=9, drink=9, energy=9)
        ach = dict.fromkeys(ACHIEVEMENTS, 0)
        for t in range(T):
            if rng.random() < 0.1:
                inv["wood"] += 1
                ach["collect_wood"] += 1
            if rng.random() < 0.03:
                inv["sapling"] += 1
                ach["collect_sapling"] += 1
            for vital in ("food", "drink"):
                if rng.random() < 0.04:
                    inv[vital] = max(inv[vital] - 1, 1)
            inventory[b, t], achievements[b, t] = dict(inv), dict(ach)
    action = np.eye(ACTIONS, dtype=np.float32)[rng.integers(0, ACTIONS, (B, T))]
    action[:, 0] = 0  # the first transition of an episode has no action
    is_first = np.zeros((B, T), bool)
    is_first[:, 0] = True
    return {
        "image": rng.integers(0, 256, (B, T, 64, 64, 3), dtype=np.uint8),
        "action": action, "logprob": np.zeros((B, T), np.float32),
        "reward": (rng.random((B, T)) < 0.05).astype(np.float32), "discount": np.ones((B, T), np.float32),
        "is_first": is_first, "is_last": np.zeros((B, T), bool), "is_terminal": np.zeros((B, T), bool),
        "flattened_grid": (semantic.reshape(B, T, 63) / 18).astype(np.float32),
        "flattened_inventory": np.array([[list(d.values()) for d in row] for row in inventory], np.float32) / 10,
        "flattened_achievements": np.array([[list(d.values()) for d in row] for row in achievements], np.float32) / 10,
        "semantic": semantic.astype(np.int32), "inventory": inventory, "achievements": achievements,
    }


def cpu_info():
    info = {}
    for line in open("/proc/cpuinfo"):
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "model") and key not in info:
            info[key] = value.strip()
    return info


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--authors-repo", required=True, help="a checkout of m-barker/somniloquy-dreamer-v3")
    parser.add_argument("--preset", default="crafter-language-small", help="a configs.yaml preset of theirs")
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    repo = os.path.abspath(args.authors_repo)
    sys.path.insert(0, repo)
    import torch
    import models
    import tools
    from narration.crafter_narrator import CrafterNarrator
    torch.set_num_threads(args.threads)
    tools.set_seed_everywhere(args.seed)
    config = load_config(repo, args.preset)

    box = lambda *shape: types.SimpleNamespace(shape=shape)  # what WorldModel reads of their gym Dict space
    spaces = {"image": box(64, 64, 3), "is_first": box(1), "is_last": box(1), "is_terminal": box(1),
              "log_reward": box(1), "flattened_grid": box(63), "flattened_inventory": box(16),
              "flattened_achievements": box(22)}  # envs/crafter.py's observation_space, less log_achievement_*
    wm = models.WorldModel(types.SimpleNamespace(spaces=spaces), None, 0, config, narrator=CrafterNarrator())
    wm.requires_grad_(False)  # as their main() does to the agent; _train turns grads on (tools.RequiresGrad)
    batch = synthetic_batch(np.random.default_rng(args.seed))
    narrations = tools.generate_batch_narrations(wm.narrator, {k: batch[k] for k in config.narrator["narration_key"]},
                                                 config.enc_max_length, config.dec_max_length, wm.vocab, "cpu",
                                                 batch["is_first"], config)
    tokens = (narrations != 0).sum(1).float()

    times = []
    for i in range(args.warmup + args.repeats):
        data = {k: v.copy() for k, v in batch.items()}  # a fresh batch: preprocess scales "discount" in place
        start = time.perf_counter()
        wm._train(data)
        if i >= args.warmup:
            times.append(time.perf_counter() - start)

    t = np.array(times)
    th = config.translator_head
    result = {
        "median_s": float(np.median(t)), "p25_s": float(np.percentile(t, 25)), "p75_s": float(np.percentile(t, 75)),
        "min_s": float(t.min()), "max_s": float(t.max()), "repeats": len(t), "warmup": args.warmup,
        "config": {"preset": args.preset, "batch": config.batch_size, "seq_len": config.batch_length,
                   "cnn_depth": config.encoder["cnn_depth"], "deter": config.dyn_deter, "hidden": config.dyn_hidden,
                   "stoch": config.dyn_stoch, "classes": config.dyn_discrete, "units": config.units,
                   "d_model": th["token_embed_size"], "heads": th["attention_heads"], "enc_layers": th["encoder_blocks"],
                   "dec_layers": th["decoder_blocks"], "ff": th["out_head_dim"], "vocab": len(wm.vocab),
                   "window": config.enc_max_length, "narration_pad_len": config.dec_max_length,
                   "language_grads": config.language_grads},
        "narration_tokens_mean": float(tokens.mean()), "narrations_per_batch": int(narrations.shape[0]),
        "parameters": sum(p.numel() for p in wm.parameters()),
        "threads": torch.get_num_threads(), "torch": torch.__version__, "cpu": cpu_info(),
    }
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
