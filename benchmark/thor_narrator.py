"""The AI2THOR narrator on random play WITHOUT the simulator: how informative its sentences are.

No AI2THOR build can be downloaded on this project's machines, so this runs envs.Thor against the tests'
ScriptedThorController: a scripted stand-in for ai2thor's Controller, NOT the simulator (FloorPlan10's real
initial object metadata, an agent on a 0.25 m grid, objects changed by simple rules; see test_somniloquy.py).
What it measures is a property of the narrator under the stand-in's dynamics, not a result on AI2THOR:
16-step windows of uniform-random play, the most frequent narration (the constant sentence) scored with mean
sentence BLEU-4 against all of them, the share of windows with an interaction, and a few examples.

Writes benchmark/results/thor_narrator.md. Run from the repository root:
    python benchmark/thor_narrator.py [--steps 6000]
"""

import argparse
import collections
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import envs  # noqa: E402
import narrators  # noqa: E402
import somniloquy as S  # noqa: E402
from test_somniloquy import ScriptedThorController  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=6000, help="uniform-random env steps")
    args = parser.parse_args()
    env, rng = envs.Thor(controller=ScriptedThorController()), np.random.default_rng(0)
    episodes, states = [], None
    for t in range(args.steps):
        if states is None:
            states = [env.reset()[1]["narrator_state"]]
        _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
        states.append(info["narrator_state"])
        if terminated or truncated or t == args.steps - 1:
            episodes.append(np.array(states))
            states = None
    length = S.ENV_DEFAULTS["thor"]["horizon"] + 1
    said = [narrators.narrate_thor(ep[s:s + length]) for ep in episodes for s in range(0, len(ep) - length + 1, length)]
    constant, _ = collections.Counter(said).most_common(1)[0]
    bleu = float(np.mean([S.sentence_bleu4(constant, n) for n in said]))
    acting = float(np.mean(["not interact" not in n for n in said]))
    lines = ["# The AI2THOR narrator on uniform-random play in the scripted stand-in (not the simulator)", "",
             f"`python benchmark/thor_narrator.py --steps {args.steps}`: {len(said)} windows of {length} states, "
             f"{len(set(said))} distinct narrations, {np.mean([len(n.split()) for n in said]):.1f} words on average; "
             f"{100 * acting:.0f}% of windows say an interaction.", "",
             f"Constant sentence \"{constant}\": mean sentence BLEU-4 {bleu:.3f} against all of them.", "",
             "Examples:", ""] + [f"- {n}" for n in sorted(set(said), key=said.index)[:8]]
    open(os.path.join(OUT, "thor_narrator.md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
