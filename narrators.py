"""Rule-based narrators (paper Section 4): true environment states in, one English sentence out.

A narrator is only a source of supervision for the translator and a reference for the evaluators; the world
model never sees its input. Sentences are lowercase words from a fixed vocabulary, so a word-level
tokenizer is exact.
"""

import numpy as np

from envs import GOAL_TYPES, front_object

PAD, BOS, EOS = 0, 1, 2
SPECIALS = ("<pad>", "<bos>", "<eos>")


class Vocab:
    """Word-level tokenizer: word <-> id, with PAD/BOS/EOS."""

    def __init__(self, words):
        self.words = list(SPECIALS) + sorted(set(words))
        self.index = {w: i for i, w in enumerate(self.words)}

    def __len__(self):
        return len(self.words)

    def encode(self, sentence: str) -> list[int]:
        return [BOS] + [self.index[w] for w in sentence.split()] + [EOS]

    def decode(self, ids) -> str:
        """Ids to a sentence: BOS and PAD are skipped, everything after the first EOS is dropped."""
        out = []
        for i in ids:
            i = int(i)
            if i == EOS:
                break
            if i not in (PAD, BOS):
                out.append(self.words[i])
        return " ".join(out)


# ---------------------------------------------------------------------------------------------------------
# BabyAI GoToLocal: which objects the agent went to (faced while adjacent), in the order it first went to
# each, and whether it moved. Every sentence has at least 4 words, so sentence BLEU-4 is defined on it.
# Reaching an object says "go to the <colour> <type>" verbatim, so the paper's substring entailment of a
# goal such as "go to the blue ball" (Section 5.1) is exact.
# ---------------------------------------------------------------------------------------------------------

BABYAI_COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
BABYAI_VOCAB = Vocab("i will move around turn in place stay still and go to the then".split()
                     + list(BABYAI_COLORS) + list(GOAL_TYPES))


def narrate_babyai(states: np.ndarray) -> str:
    """states: (L, 5) narrator states (x, y, dir, front_type, front_color) of consecutive steps, L >= 1."""
    states = np.asarray(states)
    if (states[:, :2] != states[0, :2]).any():
        sentence = "i will move around"
    elif (states[:, 2] != states[0, 2]).any():
        sentence = "i will turn in place"
    else:
        sentence = "i will stay still"
    visits = []
    for row in states:  # objects faced, in the order of the first time each was faced
        current = front_object(row)
        if current is not None and current not in visits:
            visits.append(current)
    if visits:
        sentence += " and " + " then ".join(f"go to the {color} {obj_type}" for color, obj_type in visits)
    return sentence


def babyai_goals(objects) -> list[str]:
    """The goals a layout offers: one per distinct (colour, type) object in it."""
    return sorted({f"go to the {color} {obj_type}" for color, obj_type in objects})


def parse_babyai_goal(goal: str) -> tuple[str, str]:
    """'go to the blue ball' -> ('blue', 'ball'); ValueError for anything the narrator can never say."""
    words = goal.lower().split()
    if len(words) != 5 or words[:3] != ["go", "to", "the"] or words[3] not in BABYAI_COLORS \
            or words[4] not in GOAL_TYPES:
        raise ValueError(f"goal {goal!r} is not of the form 'go to the <colour> <key|ball|box>'")
    return words[3], words[4]
