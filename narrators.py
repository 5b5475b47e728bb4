"""Rule-based narrators (paper Section 4): true environment states in, one English sentence out.

A narrator is only a source of supervision for the translator and a reference for the evaluators; the world
model never sees its input. Sentences are lowercase words from a fixed vocabulary, so a word-level
tokenizer is exact.
"""

import re

import numpy as np

from envs import GOAL_TYPES, REGIONS, TELEPORT_GOAL, TELEPORTERS, front_object, teleport_distances

PAD, BOS, EOS = 0, 1, 2
SPECIALS = ("<pad>", "<bos>", "<eos>")


def normalise(text: str) -> str:
    """Text as people type it -> the narrators' words: lowercase, punctuation and quotes dropped, single spaces."""
    return " ".join(re.sub(r"[^\w\s]", " ", text.lower()).split())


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


# ---------------------------------------------------------------------------------------------------------
# Stochastic teleporter: the region the agent starts in, each teleporter it goes through and where it lands,
# then whether it reaches, moves towards or away from the goal. Each teleporter's destinations lie in
# different regions, so where every teleport landed can be read back from the sentence.
# ---------------------------------------------------------------------------------------------------------

REGION_OF = {cell: name for name, cells in REGIONS.items() for cell in cells}
GOAL_DISTANCE = teleport_distances()
TELEPORT_ENDINGS = ("reach the goal", "move towards the goal", "move away from the goal",
                    "stay as far from the goal")
TELEPORT_VOCAB = Vocab(" ".join(["i start in the then take teleporter to and", *TELEPORT_ENDINGS, *REGIONS,
                                 *TELEPORTERS]).split())


def narrate_teleport(states: np.ndarray) -> str:
    """states: (L, 5) narrator states (x, y, dir, teleporter, destination) of consecutive steps, L >= 1."""
    states = np.asarray(states)
    first, last = tuple(states[0, :2]), tuple(states[-1, :2])
    sentence = f"i start in the {REGION_OF[first]}"
    names = list(TELEPORTERS)
    for row in states[1:]:  # a teleport recorded on the first state happened before the window
        if row[3] >= 0:
            name = names[row[3]]
            sentence += f" then take the {name} teleporter to the {REGION_OF[TELEPORTERS[name][2][row[4]][0]]}"
    if last == TELEPORT_GOAL:
        ending = TELEPORT_ENDINGS[0]
    elif GOAL_DISTANCE[last] < GOAL_DISTANCE[first]:
        ending = TELEPORT_ENDINGS[1]
    elif GOAL_DISTANCE[last] > GOAL_DISTANCE[first]:
        ending = TELEPORT_ENDINGS[2]
    else:
        ending = TELEPORT_ENDINGS[3]
    return f"{sentence} and {ending}"


_TELEPORT_USE = rf"take the ({'|'.join(TELEPORTERS)}) teleporter to the ({'|'.join(REGIONS)})"
_TELEPORT_SENTENCE = re.compile(rf"i start in the (?:{'|'.join(REGIONS)})((?: then {_TELEPORT_USE})*) and "
                                rf"(?:{'|'.join(TELEPORT_ENDINGS)})")


def read_teleports(sentence: str):
    """The (teleporter, destination region) pairs a sentence says, in order; None if it does not parse."""
    match = _TELEPORT_SENTENCE.fullmatch(sentence)
    return None if match is None else re.findall(_TELEPORT_USE, match.group(1))
