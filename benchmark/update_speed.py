"""One world-model + translator update on Crafter's 64x64 pixels at B16 x T64: this file's default configuration,
and (when given the paper authors' code and a Python that runs it) theirs right after it, on the same machine.

Times ``train_step`` (Algorithm 1 lines 9-20: replay sample, translation windows and narrations, posterior pass,
losses, backward, Adam) on a replay of 2,000 random Crafter steps: ``--warmup`` updates untimed, then
``--repeats`` timed ones; median and spread. The authors' side is benchmark/authors_update_speed.py, run with
their code and their own environment. Writes benchmark/results/update_speed.{json,md}. From the repository root:
    python benchmark/update_speed.py [--repeats 30] [--authors-python P --authors-repo DIR] [-- flags]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import somniloquy as S  # noqa: E402
from online_runs import machine  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def spread(times):
    t = np.array(times)
    return {"median_s": float(np.median(t)), "p25_s": float(np.percentile(t, 25)), "p75_s": float(np.percentile(t, 75)),
            "min_s": float(t.min()), "max_s": float(t.max()), "repeats": len(t)}


def ours(repeats, warmup, flags, threads):
    torch.set_num_threads(threads)
    cfg = S.parse_config(["--env", "crafter", *flags])
    run = S.Run(cfg, S.ENVS["crafter"], tempfile.mkdtemp())  # prefill: 2,000 uniform-random steps
    times = []
    for i in range(warmup + repeats):
        start = time.perf_counter()
        S.train_step(run.wm, run.opt, run.replay, run.spec.narrate, cfg, run.rng)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    sizes = {k: getattr(cfg, k) for k in ("batch", "seq_len", "cnn_depth", "deter", "stoch", "classes", "hidden",
                                          "d_model", "enc_layers", "dec_layers", "trans_windows")}
    return {**spread(times), "config": sizes, "threads": torch.get_num_threads(),
            "parameters": sum(p.numel() for p in run.wm.parameters())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--authors-python", help="a Python that can import the authors' code")
    parser.add_argument("--authors-repo", help="a checkout of github.com/m-barker/somniloquy-dreamer-v3")
    parser.add_argument("flags", nargs="*", help="flags for somniloquy.py's configuration (after --)")
    args = parser.parse_args()
    result = {"machine": machine(), "ours": ours(args.repeats, args.warmup, args.flags, args.threads)}
    print("ours:", json.dumps(result["ours"]), flush=True)
    if args.authors_python and args.authors_repo:
        script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "authors_update_speed.py")
        out = subprocess.run([args.authors_python, script, "--authors-repo", args.authors_repo, "--repeats",
                              str(args.repeats), "--warmup", str(args.warmup), "--threads", str(args.threads)],
                             capture_output=True, text=True, check=True).stdout
        result["authors"] = json.loads(out.strip().splitlines()[-1])
        result["speedup_median"] = result["authors"]["median_s"] / result["ours"]["median_s"]
        print("authors:", json.dumps(result["authors"]), flush=True)
    os.makedirs(OUT, exist_ok=True)
    json.dump(result, open(os.path.join(OUT, "update_speed.json"), "w"), indent=2)
    rows = [(name, r) for name, r in (("this file", result["ours"]), ("paper authors' code", result.get("authors")))
            if r]
    lines = [f"# One world-model + translator update, Crafter 64x64 pixels, B16 x T64 ({result['machine']})", "",
             f"{args.warmup} untimed updates, then {args.repeats} timed ones, {args.threads} threads, one after the "
             "other on one machine.", "", "| code | configuration | median | p25 - p75 | min - max |",
             "| --- | --- | --- | --- | --- |"]
    for name, r in rows:
        lines.append(f"| {name} | {r['config']} | {r['median_s']:.3f} s | {r['p25_s']:.3f} - {r['p75_s']:.3f} s | "
                     f"{r['min_s']:.3f} - {r['max_s']:.3f} s |")
    if "speedup_median" in result:
        lines += ["", f"Speed-up (median over median): {result['speedup_median']:.1f}x"]
    open(os.path.join(OUT, "update_speed.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
