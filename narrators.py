"""Rule-based narrators (paper Section 4): true environment states in, one English sentence out.

A narrator is only a source of supervision for the translator and a reference for the evaluators; the world
model never sees its input. Sentences are lowercase words from a fixed vocabulary, so a word-level
tokenizer is exact.
"""

import math
import re

import numpy as np

from envs import (CRAFTER_ACHIEVEMENTS, CRAFTER_IDS, CRAFTER_ITEMS, CRAFTER_STATE, CRAFTER_VIEW, GOAL_TYPES, REGIONS,
                  TELEPORT_GOAL, TELEPORTERS, THOR_ACTIONS, THOR_STATE, THOR_TYPES, front_object, teleport_distances)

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


def goal_clauses(goal: str) -> list[str]:
    """'Go to the red key, then go to the blue ball' -> ['go to the red key', 'go to the blue ball'] (normalised,
    split at each "then"; a clause left empty stays, to be refused)."""
    return [clause.strip() for clause in re.split(r"\bthen\b", normalise(goal))]


def parse_babyai_goal(goal: str) -> tuple[tuple[str, str], ...]:
    """'go to the red key, then go to the blue ball' -> (('red', 'key'), ('blue', 'ball')): the object of each clause,
    in order (one for a single goal); ValueError for a goal the narrator can never say."""
    objects = []
    for clause in goal_clauses(goal):
        words = clause.split()
        if len(words) != 5 or words[:3] != ["go", "to", "the"] or words[3] not in BABYAI_COLORS \
                or words[4] not in GOAL_TYPES:
            raise ValueError(f"goal clause {clause!r} is not of the form 'go to the <colour> <key|ball|box>'")
        objects.append((words[3], words[4]))
    return tuple(objects)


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


# ---------------------------------------------------------------------------------------------------------
# Crafter: what the agent will do, in words it could predict from what it sees. A sentence is
#     movement [" and " event (" then " event)*] [" and die"]
#     movement: "i will keep sleeping" | "i will stay in place" | "i will turn " FACING | "i will walk " COMPASS
#     event:    what it did (CRAFTER_DOINGS) | "come next to a zombie" | "come next to a skeleton" | "fall asleep"
#               | "wake up" | a health loss (HARMS: to what, where the state shows it) | "regain health",
#               with "twice", "three times" or "many times" after an event repeated in a row.
# - The walk is the compass sector (45 degrees) of the net displacement, so one sideways step in a walk east
#   leaves it "walk east"; "stay in place" is exactly no displacement, and a turn on the spot (a move into a
#   tree turns the agent without moving it) is said as the way it then faces.
# - Words decided by chance the agent cannot see are left out: a cow coming next to it (cows wander at
#   random) and collecting a sapling (found with probability 0.1 per try). Zombies are said: they come for
#   the agent. benchmark/crafter_ceiling.py measures how much of a narration chance leaves unforeseeable.
# - Only what changes is said, no list of the materials in view and no block of vitals, so that one constant
#   sentence scores low BLEU against narrations of play and a good score means something.
# ---------------------------------------------------------------------------------------------------------

CRAFTER_DOINGS = {  # achievement counter -> what the agent did (waking up is read from the sleeping flag)
    "collect_wood": "collect wood", "collect_stone": "collect stone",
    "collect_coal": "collect coal", "collect_iron": "collect iron", "collect_diamond": "collect a diamond",
    "collect_drink": "drink water", "place_table": "place a table", "place_stone": "place stone",
    "place_furnace": "place a furnace", "place_plant": "plant a sapling", "eat_cow": "eat a cow",
    "eat_plant": "eat a plant", "defeat_zombie": "defeat a zombie", "defeat_skeleton": "defeat a skeleton",
    **{f"make_{m}_{tool}": f"make a {m} {tool}" for m in ("wood", "stone", "iron") for tool in ("pickaxe", "sword")}}
CREATURES = ("zombie", "skeleton")  # said when they come next to the agent
HARMS = ("lose health to a zombie", "lose health to an arrow", "lose health to lava", "lose health from hunger",
         "lose health from thirst", "lose health from tiredness", "lose health")
TIMES = {2: "twice", 3: "three times"}  # more than three: "many times"
COMPASS = ("east", "south east", "south", "south west", "west", "north west", "north", "north east")  # y grows south
FACING = {(0, -1): "north", (0, 1): "south", (1, 0): "east", (-1, 0): "west"}
CRAFTER_VOCAB = Vocab(" ".join(["i will walk stay in place keep sleeping turn and then die fall asleep wake up",
                                "regain health come next to a many times", *CRAFTER_DOINGS.values(), *CREATURES,
                                *HARMS, *TIMES.values(), *COMPASS]).split())


def in_order(events) -> str:
    """Events in time order joined by "then"; repeats of one event in a row said once with their count."""
    said = []  # [event, times]
    for e in events:
        if said and said[-1][0] == e:
            said[-1][1] += 1
        else:
            said.append([e, 1])
    return " then ".join(e if n == 1 else f"{e} {TIMES.get(n, 'many times')}" for e, n in said)


def _next_to(view, kind):
    """Whether a creature (or arrow) is in one of the 8 cells around the player: view (L, 9, 7) -> (L,) bool."""
    cx, cy = CRAFTER_VIEW[0] // 2, CRAFTER_VIEW[1] // 2
    return (view[:, cx - 1:cx + 2, cy - 1:cy + 2] == CRAFTER_IDS[kind]).any((1, 2))


def _harm(view, inventory, step):
    """Why health fell on arriving in state t, as far as states t-1 and t show it: view (2, 9, 7) of t-1, t,
    inventory name -> value at t, step (dx, dy) the move into t."""
    cx, cy = CRAFTER_VIEW[0] // 2 + step[0], CRAFTER_VIEW[1] // 2 + step[1]
    if _next_to(view, "zombie").any():
        return HARMS[0]
    if _next_to(view, "arrow").any():
        return HARMS[1]
    if inventory["health"] == 0 and view[0, cx, cy] == CRAFTER_IDS["lava"]:  # walked into the lava it faced
        return HARMS[2]
    for need, harm in zip(("food", "drink", "energy"), HARMS[3:6]):
        if inventory[need] == 0:
            return harm
    return HARMS[6]


def narrate_crafter(states: np.ndarray) -> str:
    """states: (L, 106) Crafter narrator states (envs.CRAFTER_STATE) of consecutive steps, L >= 1."""
    states = np.asarray(states)
    view = states[:, CRAFTER_STATE["view"]].reshape(-1, *CRAFTER_VIEW)  # (L, 9, 7)
    inventory = states[:, CRAFTER_STATE["inventory"]]  # (L, 16)
    health = inventory[:, CRAFTER_ITEMS.index("health")]  # (L,)
    achieved = np.diff(states[:, CRAFTER_STATE["achievements"]], axis=0)  # (L-1, 22) new per step
    asleep = states[:, CRAFTER_STATE["sleeping"]].astype(bool)  # (L,)
    pos = states[:, CRAFTER_STATE["position"]]  # (L, 2)
    facing = states[:, CRAFTER_STATE["facing"]]  # (L, 2)
    dx, dy = pos[-1] - pos[0]
    if asleep.all():
        sentence = "i will keep sleeping"
    elif dx == 0 and dy == 0:
        turned = tuple(facing[-1]) != tuple(facing[0])
        sentence = f"i will turn {FACING[tuple(facing[-1])]}" if turned else "i will stay in place"
    else:
        sentence = f"i will walk {COMPASS[round(math.atan2(dy, dx) / (math.pi / 4)) % 8]}"
    near = {c: _next_to(view, c) for c in CREATURES}  # (L,) each
    events = [f"come next to a {c}" for c in CREATURES if near[c][0]]
    for t in range(1, len(states)):  # what happened on arriving in state t
        events += [f"come next to a {c}" for c in CREATURES if near[c][t] and not near[c][:t].any()]
        if asleep[t] != asleep[t - 1]:
            events.append("fall asleep" if asleep[t] else "wake up")
        events += [CRAFTER_DOINGS[a] for a, n in zip(CRAFTER_ACHIEVEMENTS, achieved[t - 1])
                   if n > 0 and a in CRAFTER_DOINGS]
        if health[t] < health[t - 1]:
            events.append(_harm(view[t - 1:t + 1], dict(zip(CRAFTER_ITEMS, inventory[t])), pos[t] - pos[t - 1]))
        elif health[t] > health[t - 1]:
            events.append("regain health")
    if events:
        sentence += " and " + in_order(events)
    return sentence + " and die" * bool(health[-1] == 0)


# ---------------------------------------------------------------------------------------------------------
# AI2THOR: where the agent starts (the nearest landmark of the kitchen), then in time order the landmarks it
# walks to (on the floor plane, with hysteresis: a landmark is walked to once it is 0.5 m nearer than the
# current one, so a walk is not said again every half metre) and each interaction that succeeded, with object
# names in words; "not interact" when there was none. The action recorded on a window's first state was taken
# before the window and is not said. The start comes first and "i will" after it, so that no long run of words
# begins every sentence: one constant sentence then matches few 4-grams (benchmark/thor_narrator.py).
# ---------------------------------------------------------------------------------------------------------

THOR_LANDMARKS = {  # (x, z) in metres, from FloorPlan10's object metadata (the stove: the middle of its burners)
    "fridge": (0.97, 1.25), "stove": (0.96, -1.30), "sink": (-0.70, -0.65), "coffee machine": (0.89, -2.13),
    "toaster": (0.98, 0.33), "shelves": (-1.64, 2.72), "chairs": (-1.84, -0.50), "garbage can": (-0.95, 0.58),
    "window": (0.02, -2.64)}
HYSTERESIS = 0.5  # metres
THOR_DOINGS = {"PickupObject": "pick up the {o}", "PutObject": "put the {o} {on} the {r}",
               "DropHandObject": "drop the {o}", "ThrowObject": "throw the {o}", "OpenObject": "open the {o}",
               "CloseObject": "close the {o}", "SliceObject": "slice the {o}", "BreakObject": "break the {o}",
               "ToggleObjectOn": "turn on the {o}", "ToggleObjectOff": "turn off the {o}"}
THOR_CONTAINERS = {"Fridge", "Microwave", "Cabinet", "Drawer", "Sink", "SinkBasin", "Pot", "Pan", "Bowl", "Cup", "Mug",
                   "GarbageCan", "Toaster"}  # put *in* these, *on* the rest


def thor_words(object_type: str) -> str:
    """An object type in words: StoveKnob -> stove knob, AppleSliced -> apple slice, EggCracked -> cracked egg."""
    if object_type == "EggCracked":
        return "cracked egg"
    words = re.sub(r"(?<=[a-z])(?=[A-Z])", " ", object_type).lower()
    return words[:-len(" sliced")] + " slice" if words.endswith(" sliced") else words


THOR_VOCAB = Vocab(" ".join(["by the i will walk to then and not interact in on",
                             *(d.format(o="", on="", r="") for d in THOR_DOINGS.values()), *THOR_LANDMARKS,
                             *map(thor_words, THOR_TYPES), *TIMES.values(), "many times"]).split())


def _landmarks_walked(xz: np.ndarray) -> tuple[str, list]:
    """xz: (L, 2) positions -> the landmark nearest the start, and [(t, landmark)] for each landmark walked to by
    step t: with hysteresis, a landmark is walked to once it is HYSTERESIS nearer than the current one."""
    names, spots = list(THOR_LANDMARKS), np.array(list(THOR_LANDMARKS.values()))  # (G, 2) G landmarks
    dist = np.linalg.norm(xz[:, None] - spots[None], axis=-1)  # (L, G)
    start = at = int(dist[0].argmin())
    walked = []
    for t, d in enumerate(dist[1:], 1):
        if d.min() < d[at] - HYSTERESIS:
            at = int(d.argmin())
            walked.append((t, names[at]))
    return names[start], walked


def narrate_thor(states: np.ndarray) -> str:
    """states: (L, 8) AI2THOR narrator states (envs.THOR_STATE) of consecutive steps, L >= 1."""
    states = np.asarray(states)
    start, walked = _landmarks_walked(states[:, THOR_STATE["position"]])
    events = dict((t, [f"walk to the {name}"]) for t, name in walked)  # step -> what happened on arriving there
    touched_any = False
    for t, row in enumerate(states[1:], 1):  # the first state's action was taken before the window
        action = THOR_ACTIONS[int(row[THOR_STATE["action"]])]
        if row[THOR_STATE["success"]] and action in THOR_DOINGS:
            touched, receptacle = (THOR_TYPES[int(row[THOR_STATE[k]]) - 1] if row[THOR_STATE[k]] else None
                                   for k in ("object", "receptacle"))  # numbered from 1, 0: none
            events.setdefault(t, []).append(THOR_DOINGS[action].format(
                o=thor_words(touched), r=receptacle and thor_words(receptacle),
                on="in" if receptacle in THOR_CONTAINERS else "on"))
            touched_any = True
    said = [e for t in sorted(events) for e in events[t]]
    ending = "" if touched_any else (" and not interact" if said else "not interact")
    return f"by the {start} i will " + in_order(said) + ending
