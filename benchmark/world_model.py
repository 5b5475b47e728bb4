"""Benchmark of the world-model phase (issue: DreamerV3 + translator on BabyAI, Algorithm 1).

Measures, on this machine:
  1. env steps/s of the BabyAI wrapper under a uniform-random policy;
  2. the default command ``python somniloquy.py --env babyai`` from nothing: wall time, peak memory,
     world-model updates/s, and its translation report (exact match and BLEU-4, posterior and prior);
  3. the time of one world-model update (translator included, B16 x T64) at the paper authors' small
     configuration: deter 256, hidden 128, 32 x 48 latents, translator d_model 256 / 2 heads / 2+2 layers /
     feed-forward 256 / up to 200 tokens, on a 10x10x3 symbolic grid.

Writes benchmark/results/world_model.json and .md. Run from the repository root:
    python benchmark/world_model.py            # about 12 minutes on 2 CPU cores
    python benchmark/world_model.py --skip-run # only 1 and 3; 2 is kept from the last full run
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import narrators  # noqa: E402
import somniloquy as S  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def env_steps_per_s(steps=20_000):
    env, rng = envs.make_env("babyai"), np.random.default_rng(0)
    env.reset()
    t = time.perf_counter()
    for _ in range(steps):
        if env.step(int(rng.integers(3)))[3]:
            env.reset()
    return steps / (time.perf_counter() - t)


def default_run(run_dir):
    cmd = [sys.executable, "somniloquy.py", "--env", "babyai", "--run-dir", run_dir, "--retrain"]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # Linux reports KiB
    report = json.load(open(os.path.join(run_dir, "wm_report.json")))
    return {"command": "python somniloquy.py --env babyai", "wall_s": round(wall, 1),
            "peak_memory_mb": round(peak_mb), **{k: report[k] for k in ("explore_s", "train_s", "updates_per_s")},
            "windows": report["windows"],
            "posterior": {k: report["posterior"][k] for k in ("exact_match", "bleu4")},
            "prior": {k: report["prior"][k] for k in ("exact_match", "bleu4")}}


def authors_config_update(repeats=10):
    """One full world-model update (forward, backward, Adam) at the authors' small configuration."""
    torch.manual_seed(0)
    cfg = S.parse_config(["--deter", "256", "--hidden", "128", "--stoch", "32", "--classes", "48",
                          "--d-model", "256", "--heads", "2", "--enc-layers", "2", "--dec-layers", "2",
                          "--ff", "256", "--max-tokens", "200"])
    obs_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (10, 10, 3), np.uint8),
                                 "direction": gym.spaces.Discrete(4)})
    wm = S.WorldModel((S.GridEncoder, S.GridDecoder), obs_space, 3, narrators.BABYAI_VOCAB, cfg)
    opt = torch.optim.Adam(wm.parameters(), lr=cfg.wm_lr, eps=1e-8)
    # real BabyAI actions, resets and narrations, each observation replaced by a random 10x10 symbolic grid
    # (the content does not change the cost); the step timed is the one training runs
    rng = np.random.default_rng(0)
    replay = S.Replay()
    for ep in S.explore(envs.make_env("babyai"), 5000, rng, rewarded=False, desc="data"):
        ep["image"] = np.stack([rng.integers(0, n, (len(ep["image"]), 10, 10), dtype=np.uint8)
                                for n in S.GRID_CHANNELS], -1)
        replay.add_episode(ep)

    def update():
        S.train_step(wm, opt, replay, narrators.narrate_babyai, cfg, rng)

    for _ in range(3):
        update()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        update()
        times.append(time.perf_counter() - t)
    return {"update_s_median": round(float(np.median(times)), 3), "authors_update_s": 2.4,
            "speedup": round(2.4 / float(np.median(times)), 1),
            "params": sum(p.numel() for p in wm.parameters())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skip-run", action="store_true", help="skip the full default run")
    args = parser.parse_args()
    os.makedirs(OUT, exist_ok=True)
    machine = f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}, torch {torch.__version__}"
    results = {"machine": machine, "torch_threads": torch.get_num_threads(),
               "env_steps_per_s": round(env_steps_per_s())}
    print(results)
    results["authors_config"] = authors_config_update()
    print(results["authors_config"])
    previous = os.path.join(OUT, "world_model.json")
    if not args.skip_run:
        results["default_run"] = default_run(os.path.join("runs", "benchmark-babyai"))
        print(results["default_run"])
    elif os.path.exists(previous) and "default_run" in json.load(open(previous)):
        results["default_run"] = json.load(open(previous))["default_run"]  # kept from the last full run
    json.dump(results, open(os.path.join(OUT, "world_model.json"), "w"), indent=2)
    lines = [f"# World-model phase on BabyAI ({machine})", "",
             f"- env steps/s (uniform random): {results['env_steps_per_s']}",
             f"- authors' configuration, one world-model update B16 x T64 incl. translator: "
             f"{results['authors_config']['update_s_median']} s (their code: ~2.4 s; "
             f"{results['authors_config']['speedup']}x faster)"]
    if "default_run" in results:
        r = results["default_run"]
        lines += [f"- `{r['command']}`: {r['wall_s']} s wall, peak memory {r['peak_memory_mb']} MB, "
                  f"exploration {r['explore_s']} s, training {r['train_s']} s ({r['updates_per_s']} updates/s)",
                  f"- posterior latents: exact match {100 * r['posterior']['exact_match']:.1f}%, "
                  f"BLEU-4 {r['posterior']['bleu4']:.3f} on {r['windows']} held-out windows",
                  f"- prior latents (open loop): exact match {100 * r['prior']['exact_match']:.1f}%, "
                  f"BLEU-4 {r['prior']['bleu4']:.3f}"]
    open(os.path.join(OUT, "world_model.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
