"""Environments of the Somniloquy experiments, set up the way the paper uses them.

Every environment here is a gymnasium env whose observation is a dict with an ``image`` (what the world
model sees) and whose ``info["narrator_state"]`` carries the true state the rule-based narrator reads
(never shown to the world model). Narrators live in ``narrators.py``.
"""

import contextlib
import copy
import functools
import io
import os

import crafter
import gymnasium as gym
import numpy as np
from minigrid.core.constants import COLOR_TO_IDX, IDX_TO_COLOR, IDX_TO_OBJECT, OBJECT_TO_IDX
from minigrid.envs.babyai.core.verifier import BeforeInstr, GoToInstr, ObjDesc
from minigrid.envs.babyai.goto import GoToLocal
from PIL import Image

# Columns of a BabyAI narrator state: agent position, direction, and the object in the cell it faces.
BABYAI_STATE = ("x", "y", "dir", "front_type", "front_color")
GOAL_TYPES = ("key", "ball", "box")


def minigrid_obs(o) -> dict:
    """What the world model sees of a MiniGrid observation: the egocentric symbolic view and the compass."""
    return {"image": o["image"], "direction": int(o["direction"])}


class BabyAIGoToLocal(gym.Env):
    """BabyAI GoToLocal frozen in one layout, reward-free and termination-free (paper Section 6.2.2).

    - Every reset rebuilds the same layout and start pose (``layout_seed``; 100 holds the paper's four goal
      objects exactly once each).
    - Only the 3 movement actions (left, right, forward): pickup would remove objects and change the layout.
    - No extrinsic reward and no termination: the mission is ignored; episodes truncate after 64 steps.
    - Observation: BabyAI's egocentric 7x7x3 symbolic view and the compass direction.
    """

    metadata = {"render_modes": []}
    max_steps = 64

    def __init__(self, layout_seed: int = 100):
        self.layout_seed = layout_seed
        self.env = GoToLocal(room_size=8, num_dists=8, max_steps=self.max_steps)
        self.action_space = gym.spaces.Discrete(3)
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (7, 7, 3), np.uint8),
            "direction": gym.spaces.Discrete(4),
        })

    def _narrator_state(self) -> np.ndarray:
        u = self.env.unwrapped
        front = u.grid.get(*u.front_pos)
        ftype = OBJECT_TO_IDX[front.type] if front is not None else OBJECT_TO_IDX["empty"]
        fcolor = COLOR_TO_IDX[front.color] if front is not None else 0
        return np.array([*u.agent_pos, u.agent_dir, ftype, fcolor], np.int64)  # (5,) see BABYAI_STATE

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        with contextlib.redirect_stdout(io.StringIO()):  # minigrid prints "Sampling rejected ..." lines
            o, _ = self.env.reset(seed=self.layout_seed)
        return minigrid_obs(o), {"narrator_state": self._narrator_state()}

    def step(self, action):
        o, _, _, truncated, _ = self.env.step(int(action))  # the mission's reward and termination are dropped
        return minigrid_obs(o), 0.0, False, truncated, {"narrator_state": self._narrator_state()}

    def frame(self) -> np.ndarray:
        """The room as a picture (RGB), for figures; the world model never sees it."""
        return self.env.unwrapped.get_frame(highlight=False, tile_size=16)

    def objects(self) -> list[tuple[str, str]]:
        """(colour, type) of every object in the layout, for the goals the layout can offer."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.env.reset(seed=self.layout_seed)
        grid = self.env.unwrapped.grid
        return [(c.color, c.type) for c in grid.grid if c is not None and c.type in GOAL_TYPES]


def babyai_goal_reached(states: np.ndarray, goal, is_first=None) -> np.ndarray:
    """The goal test on consecutive narrator states (T, 5) -> (T,) bool: at step t the agent faces the goal's last
    object, having faced the earlier ones, in that order, before t. One clause: the paper's test, facing (hence
    adjacent to) the object. goal: the (colour, type) of each clause (narrators.parse_babyai_goal); is_first (T,)
    marks where episodes start in a flat replay (a sequence starts anew there)."""
    states = np.asarray(states)
    if is_first is not None and is_first[1:].any():
        starts = np.flatnonzero(is_first[1:]) + 1
        return np.concatenate([babyai_goal_reached(part, goal) for part in np.split(states, starts)])
    facing = [(states[:, 3] == OBJECT_TO_IDX[t]) & (states[:, 4] == COLOR_TO_IDX[c]) for c, t in goal]  # (T,) each
    before = np.ones(len(states), bool)  # (T,) the clauses so far were done before step t
    for face in facing[:-1]:
        done = np.maximum.accumulate(face & before)  # (T,) this clause done by step t
        before = np.concatenate([[False], done[:-1]])
    return facing[-1] & before


def babyai_verifier(env: "BabyAIGoToLocal", goal):
    """minigrid's own check of a goal in the episode ``env`` plays: GoToInstr for one clause; for a sequence
    BeforeInstr, nested as (a then b) then c for three. Its verify(action), after each step, returns "success" once
    the goal is done. (minigrid's SeqInstr asserts that its parts are single clauses; its verify, which only calls
    theirs, works as well on a nested one, so the inner sequence is set after construction.)"""
    clauses = [GoToInstr(ObjDesc(obj_type, color)) for color, obj_type in goal]
    check = clauses[0]
    for clause in clauses[1:]:
        sequence = BeforeInstr(clauses[0], clause)
        sequence.instr_a, check = check, sequence
    check.reset_verifier(env.env.unwrapped)
    return check


def front_object(state_row) -> tuple[str, str] | None:
    """(colour, type) of the goal-type object a narrator state faces, or None."""
    name = IDX_TO_OBJECT[int(state_row[3])]
    return (IDX_TO_COLOR[int(state_row[4])], name) if name in GOAL_TYPES else None


# ---------------------------------------------------------------------------------------------------------
# The stochastic MiniGrid teleporter of the paper's supplementary (research questions 2 and 3)
# ---------------------------------------------------------------------------------------------------------

TELEPORT_LAYOUT = (  # '#' wall, B G P Q teleporters, A start (facing east), * goal; x to the right, y down
    "##########",
    "#.......*#",
    "#..###.#.#",
    "####...#.#",
    "#.G#...#.#",
    "#..#####.#",
    "####P..#.#",
    "#.B#..Q#.#",
    "#A.#...#.#",
    "##########",
)
# teleporter: (its layout letter, its colour on screen, [(destination, probability), ...])
TELEPORTERS = {
    "blue": ("B", "blue", [((1, 5), 1 / 3), ((5, 3), 1 / 3), ((4, 8), 1 / 3)]),
    "green": ("G", "green", [((2, 2), 1 / 2), ((4, 8), 1 / 2)]),
    "left purple": ("P", "purple", [((2, 8), 1 / 2), ((5, 3), 1 / 2)]),
    "right purple": ("Q", "purple", [((5, 3), 1 / 2), ((8, 8), 1 / 2)]),
}
TELEPORT_GOAL = (8, 1)
# Every open cell belongs to one region; the narrator names regions, and each teleporter's destinations lie
# in different regions, so a sentence tells where each teleport landed.
REGIONS = {
    "blue room": [(x, y) for x in (1, 2) for y in (7, 8)],
    "green room": [(x, y) for x in (1, 2) for y in (4, 5)],
    "purple room": [(x, y) for x in (4, 5, 6) for y in (6, 7, 8)],
    "top left corridor": [(x, y) for x in (1, 2) for y in (1, 2)],
    "top corridor": [(x, 1) for x in range(3, 8)] + [(6, 2)],
    "middle corridor": [(x, y) for x in (4, 5, 6) for y in (3, 4)],
    "right corridor": [(8, y) for y in range(1, 9)],
}
# Columns of a teleporter narrator state: agent position and direction, the teleporter used on this step
# (index into TELEPORTERS, -1 for none) and the index of the destination it drew (-1 for none).
TELEPORT_STATE = ("x", "y", "dir", "teleporter", "destination")


def teleport_distances():
    """Steps from every cell to the goal when each teleporter may lead to its best destination (BFS)."""
    from collections import deque
    cells = {(x, y): c for y, row in enumerate(TELEPORT_LAYOUT) for x, c in enumerate(row) if c != "#"}
    letters = {v[0]: v[2] for v in TELEPORTERS.values()}
    dist, queue = {TELEPORT_GOAL: 0}, deque([TELEPORT_GOAL])
    while queue:  # backwards from the goal: who reaches this cell in one move?
        cell = queue.popleft()
        for (x, y), c in cells.items():
            if (x, y) in dist or c in letters:
                continue
            for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                c2 = cells.get((nx, ny))
                lands = [d for d, _ in letters[c2]] if c2 in letters else [(nx, ny)]
                if c2 is not None and cell in lands:
                    dist[(x, y)] = dist[cell] + 1
                    queue.append((x, y))
                    break
    return dist


class Teleporter(gym.Env):
    """A 10x10 MiniGrid with four teleporters that move the agent to a random destination (paper suppl.).

    Stepping forward into a teleporter moves the agent to one of its destinations, drawn with the
    probabilities in TELEPORTERS from the env's own seeded RNG. Reward 1 - 0.9 * steps / 100 on reaching the
    goal, which terminates; 3 actions; time limit 100 steps. Observation: the egocentric 7x7x3 symbolic view
    and the compass direction, as for BabyAI. A teleporter is a MiniGrid floor tile in its colour.
    """

    metadata = {"render_modes": []}
    max_steps = 100

    def __init__(self):
        from minigrid.core.grid import Grid
        from minigrid.core.mission import MissionSpace
        from minigrid.core.world_object import Floor, Goal, Wall
        from minigrid.minigrid_env import MiniGridEnv

        class _Grid(MiniGridEnv):
            def _gen_grid(self, width, height):
                self.grid = Grid(width, height)
                for y, row in enumerate(TELEPORT_LAYOUT):
                    for x, c in enumerate(row):
                        if c == "#":
                            self.grid.set(x, y, Wall())
                        elif c == "*":
                            self.grid.set(x, y, Goal())
                        elif c == "A":
                            self.agent_pos, self.agent_dir = (x, y), 0
                for name, (letter, color, _) in TELEPORTERS.items():
                    pos = next((x, y) for y, row in enumerate(TELEPORT_LAYOUT) for x, c in enumerate(row)
                               if c == letter)
                    self.grid.set(*pos, Floor(color))

        self.env = _Grid(MissionSpace(lambda: "reach the goal"), width=10, height=10, max_steps=self.max_steps,
                         see_through_walls=False)
        self.positions = {name: next((x, y) for y, row in enumerate(TELEPORT_LAYOUT) for x, c in enumerate(row)
                                     if c == letter) for name, (letter, _, _) in TELEPORTERS.items()}
        self.action_space = gym.spaces.Discrete(3)
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (7, 7, 3), np.uint8),
            "direction": gym.spaces.Discrete(4),
        })

    def frame(self) -> np.ndarray:
        """The grid as a picture (RGB), for figures; the world model never sees it."""
        return self.env.unwrapped.get_frame(highlight=False, tile_size=16)

    def _state(self, teleporter=-1, destination=-1):
        u = self.env.unwrapped
        return np.array([*u.agent_pos, u.agent_dir, teleporter, destination], np.int64)  # see TELEPORT_STATE

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        o, _ = self.env.reset(seed=seed)
        return minigrid_obs(o), {"narrator_state": self._state()}

    def step(self, action):
        o, reward, terminated, truncated, _ = self.env.step(int(action))
        u, used = self.env.unwrapped, (-1, -1)
        for i, (name, (_, _, targets)) in enumerate(TELEPORTERS.items()):
            if tuple(u.agent_pos) == self.positions[name]:  # stepped onto a teleporter: draw where it leads
                j = int(self.np_random.choice(len(targets), p=[p for _, p in targets]))
                u.agent_pos, used = targets[j][0], (i, j)
                o = u.gen_obs()
        return minigrid_obs(o), float(reward), terminated, truncated, {"narrator_state": self._state(*used)}


# ---------------------------------------------------------------------------------------------------------
# Crafter (paper Section 6.2.1): one fixed world per run, made deterministic, with fast resets
# ---------------------------------------------------------------------------------------------------------

CRAFTER_ITEMS = tuple(crafter.constants.items)  # health, food, drink, energy, sapling, wood, ... (16)
CRAFTER_ACHIEVEMENTS = tuple(crafter.constants.achievements)  # collect_coal ... wake_up (22)
CRAFTER_VIEW = (9, 7)  # the cells the image shows around the player, (x, y)
# Semantic ids of crafter's SemanticView: materials, then the object types in the order crafter lists them.
CRAFTER_IDS = {name: i for i, name in enumerate(["none", *crafter.constants.materials, "player", "cow", "zombie",
                                                 "skeleton", "arrow", "plant"])}
# Columns of a Crafter narrator state: the 9x7 semantic view (x-major), inventory, achievement counters,
# facing (dx, dy), sleeping, position (x, y).
_VIEW_CELLS = CRAFTER_VIEW[0] * CRAFTER_VIEW[1]
CRAFTER_STATE = {"view": slice(0, _VIEW_CELLS),
                 "inventory": slice(_VIEW_CELLS, _VIEW_CELLS + 16),
                 "achievements": slice(_VIEW_CELLS + 16, _VIEW_CELLS + 38),
                 "facing": slice(_VIEW_CELLS + 38, _VIEW_CELLS + 40),
                 "sleeping": _VIEW_CELLS + 40,
                 "position": slice(_VIEW_CELLS + 41, _VIEW_CELLS + 43)}


class _OrderedCrafter(crafter.Env):
    """crafter 1.8.3 picks the creature to despawn from a chunk's ``set``, whose order follows memory addresses,
    so one world and one action sequence diverge within ~20 steps. Ordered by position (one object per cell),
    the choice, hence every rollout, repeats within and across processes."""

    def _balance_chunk(self, chunk, objs):
        super()._balance_chunk(chunk, sorted(objs, key=lambda obj: tuple(obj.pos)))


@functools.lru_cache(maxsize=None)
def generated_crafter_world(world_seed):
    """A world as generated and its first frame, once per process: the training and evaluation envs of a run share
    it, and every reset copies it, so it never changes."""
    env = _OrderedCrafter(seed=world_seed, length=Crafter.max_steps)
    return env, env.reset()


class Crafter(gym.Env):
    """Crafter with one world per run (``world_seed``), dynamics that repeat given the reset seed, ~1 ms resets.

    - Every reset restores the world of ``world_seed`` as generated (``reset(seed=...)`` never changes it, as
      BabyAI's layout seed): world generation, the slow part of crafter's reset, runs once per process and world
      (``generated_crafter_world``); every reset copies its snapshot.
    - What moves in it does not repeat: each reset reseeds the world's generator (creatures' moves, spawns,
      a sapling's chance, night noise) from the env's own, which ``reset(seed=...)`` seeds, as the paper fixes
      the map and not the creatures. Without it every episode's cows would walk the same way.
    - Crafter's reward: +1 the first time an achievement is unlocked in an episode, health change / 10.
      Terminated on death, truncated at 1,000 steps (the paper's authors' limit). 17 actions.
    - Observation: the 64x64 RGB frame, rendered once per step (night noise draws from the world's
      generator, so an extra render would change what happens next).
    """

    metadata = {"render_modes": []}
    max_steps = 1000

    def __init__(self, world_seed: int = 0):
        self.world_seed, self._env = world_seed, None
        self.np_random = np.random.default_rng(world_seed)  # until a reset seeds it: a run repeats unseeded too
        self.action_space = gym.spaces.Discrete(len(crafter.constants.actions))
        self.observation_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)})

    def _narrator_state(self) -> np.ndarray:
        player, (w, h) = self._env._player, CRAFTER_VIEW
        world = np.pad(self._env._sem_view(), ((w // 2, w // 2), (h // 2, h // 2)))  # 0 ("none") off the map
        x, y = player.pos
        return np.concatenate([world[x:x + w, y:y + h].ravel(),  # the view centred on the player
                               [player.inventory[k] for k in CRAFTER_ITEMS],
                               [player.achievements[k] for k in CRAFTER_ACHIEVEMENTS],
                               player.facing, [player.sleeping], player.pos]).astype(np.int64)  # see CRAFTER_STATE

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        env, frame = generated_crafter_world(self.world_seed)
        self._env = copy.deepcopy(env, {id(env._textures): env._textures})  # textures are shared, never copied
        self._env._world.random.seed(int(self.np_random.integers(2 ** 31)))
        self._frame = frame.copy()
        return {"image": self._frame}, {"narrator_state": self._narrator_state()}

    def step(self, action):
        self._frame, reward, done, info = self._env.step(int(action))
        terminated = info["discount"] == 0  # death; crafter's other end is the time limit
        return ({"image": self._frame}, float(reward), bool(terminated), bool(done and not terminated),
                {"narrator_state": self._narrator_state()})

    def frame(self) -> np.ndarray:
        """The last observation: rendering again would draw from the world's generator."""
        return self._frame


# ---- AI2THOR: the paper's kitchen (FloorPlan10), reward the first pickup of each object type --------------

THOR_ACTIONS = ("MoveAhead", "MoveBack", "MoveLeft", "MoveRight", "RotateLeft", "RotateRight", "LookUp", "LookDown",
                "PickupObject", "PutObject", "DropHandObject", "ThrowObject", "OpenObject", "CloseObject",
                "SliceObject", "BreakObject", "ToggleObjectOn", "ToggleObjectOff",
                *(f"MoveHeldObject{d}" for d in ("Ahead", "Back", "Left", "Right", "Up", "Down")))  # the authors' 24
THOR_TARGETS = {  # object action -> the kind of object it acts on; the nearest visible one of that kind is used
    "PickupObject": lambda o: o["pickupable"], "PutObject": lambda o: o["receptacle"],
    "OpenObject": lambda o: o["openable"] and not o["isOpen"], "CloseObject": lambda o: o["openable"] and o["isOpen"],
    "SliceObject": lambda o: o["sliceable"] and not o["isSliced"],
    "BreakObject": lambda o: o["breakable"] and not o["isBroken"],
    "ToggleObjectOn": lambda o: o["toggleable"] and not o["isToggled"],
    "ToggleObjectOff": lambda o: o["toggleable"] and o["isToggled"]}
THOR_SLICED = ("Apple", "Bread", "Lettuce", "Potato", "Tomato")  # their slices are object types of their own
THOR_TYPES = ("Apple", "Bottle", "Bowl", "Bread", "ButterKnife", "Cabinet", "CellPhone", "Chair", "CoffeeMachine",
              "CounterTop", "CreditCard", "Cup", "DishSponge", "Drawer", "Egg", "Faucet", "Floor", "Fork", "Fridge",
              "GarbageCan", "HousePlant", "Knife", "Lettuce", "LightSwitch", "Microwave", "Mug", "Pan",
              "PaperTowelRoll", "PepperShaker", "Plate", "Pot", "Potato", "SaltShaker", "Shelf", "ShelvingUnit",
              "Sink", "SinkBasin", "SoapBottle", "Spatula", "Spoon", "Statue", "StoveBurner", "StoveKnob", "Toaster",
              "Tomato", "Vase", "Window", *(f"{t}Sliced" for t in THOR_SLICED), "EggCracked")  # FloorPlan10's, and
# what slicing and cracking make of them. A narrator state numbers them from 1 (0: none):
THOR_STATE = {"position": slice(0, 2), "heading": 2, "action": 3, "success": 4, "object": 5, "receptacle": 6,
              "held": 7}  # position (x, z) on the floor plane in metres, heading in degrees


class SimulatorUnavailable(RuntimeError):
    """No AI2THOR simulator build could be started."""


def start_thor(executable=None, size=300):
    """The AI2THOR controller in FloorPlan10: the build at ``executable``, or the one ai2thor downloads where the
    network allows (it fails here, and on any machine that cannot reach ai2thor's download host)."""
    import ai2thor.controller
    import ai2thor.platform
    how = ("point --thor-executable at a Unity build of AI2THOR 5.0.0 (the file ai2thor would run, e.g. "
           "~/.ai2thor/releases/thor-Linux64-<commit>/thor-Linux64-<commit>), or run where ai2thor can download one")
    if executable and not os.path.isfile(executable):
        raise SimulatorUnavailable(f"no AI2THOR simulator build at --thor-executable {executable!r}; {how}")
    if executable and not os.environ.get("DISPLAY"):  # ai2thor starts a given build as Linux64, an X11 program
        raise SimulatorUnavailable("--thor-executable starts the build as an X11 program and no DISPLAY is set: start "
                                   "an X server (e.g. Xvfb) and set DISPLAY, or, for a headless CloudRendering build, "
                                   "put it in ~/.ai2thor/releases/thor-CloudRendering-<commit>/ and leave the flag out")
    try:
        return ai2thor.controller.Controller(
            scene="FloorPlan10", width=size, height=size, local_executable_path=executable or None,
            platform=None if os.environ.get("DISPLAY") else ai2thor.platform.CloudRendering)
    except Exception as e:  # ai2thor reports a failed download as an invalid commit id
        raise SimulatorUnavailable(f"no AI2THOR simulator build could be started (ai2thor said {type(e).__name__}: "
                                   f"{e}); {how}")


def thor_target(objects, action):
    """The objectId an object action acts on: the nearest visible object of its kind (THOR_TARGETS), never the one
    in hand, or None."""
    suits = THOR_TARGETS[action]
    seen = [o for o in objects if o["visible"] and not o["isPickedUp"] and suits(o)]
    return min(seen, key=lambda o: o["distance"])["objectId"] if seen else None


def thor_type_id(object_type) -> int:
    """An object type's number in a narrator state: 1.. for THOR_TYPES, 0 for none."""
    if object_type is None:
        return 0
    if object_type not in THOR_TYPES:
        raise ValueError(f"object type {object_type!r} is not one of FloorPlan10's (envs.THOR_TYPES)")
    return THOR_TYPES.index(object_type) + 1


class Thor(gym.Env):
    """The paper's AI2THOR kitchen: FloorPlan10, 64x64 RGB, the authors' 24 actions.

    - An object action acts on the nearest visible object of a suitable kind (``THOR_TARGETS``); with none in
      view it is a no-op (the simulator's "Done", which changes nothing). Movement, drop and throw need no target.
    - Reward +1 the first time each object type is picked up in an episode (slices and the cracked egg are types
      of their own, as for the paper's authors); terminated when every pickupable type has been picked up,
      truncated at 1,000 steps.
    - The narrator's state per step (THOR_STATE: position and heading, the action, whether it succeeded, the
      object and receptacle it touched, the object held) is in ``info``, never in the observation.
    ``controller``: anything with AI2THOR's ``reset()`` / ``step(action=..., **args)`` returning events (the
    tests use a scripted stand-in); by default the simulator, started by ``start_thor(executable)``.
    """

    metadata = {"render_modes": []}
    max_steps = 1000
    size = 64

    def __init__(self, executable=None, controller=None):
        self.controller = controller if controller is not None else start_thor(executable)
        self.action_space = gym.spaces.Discrete(len(THOR_ACTIONS))
        self.observation_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (self.size, self.size, 3),
                                                                          np.uint8)})

    def _observe(self, event, action=0, success=False, touched=None, receptacle=None):
        frame = np.array(event.frame, dtype=np.uint8)  # a copy: the simulator's frame is read-only
        if frame.shape[:2] != (self.size, self.size):  # the authors render 300 x 300 and resize
            frame = np.array(Image.fromarray(frame).resize((self.size, self.size), Image.BILINEAR))
        self._frame, self._event = frame, event
        agent, held = event.metadata["agent"], event.metadata["inventoryObjects"]
        state = np.array([agent["position"]["x"], agent["position"]["z"], agent["rotation"]["y"], action, success,
                          thor_type_id(touched), thor_type_id(receptacle),
                          thor_type_id(held[0]["objectType"] if held else None)], dtype=np.float64)  # THOR_STATE
        return {"image": frame}, {"narrator_state": state}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        event = self.controller.reset(scene="FloorPlan10")
        unknown = {o["objectType"] for o in event.metadata["objects"]} - set(THOR_TYPES)
        if unknown:  # the narrator names every type; fail here, not thousands of steps into a run
            raise ValueError(f"the simulator's FloorPlan10 holds object types envs.THOR_TYPES lacks: {sorted(unknown)}")
        types = {o["objectType"] for o in event.metadata["objects"] if o["pickupable"]}
        self.to_pick = (types | {f"{t}Sliced" for t in types & set(THOR_SLICED)}
                        | ({"EggCracked"} if "Egg" in types else set()))  # FloorPlan10: 27 + 5 + 1 = 33
        self.picked, self.steps = set(), 0
        return self._observe(event)

    def step(self, action):
        name, objects = THOR_ACTIONS[int(action)], self._event.metadata["objects"]
        held = [o["objectType"] for o in self._event.metadata["inventoryObjects"]]
        target = thor_target(objects, name) if name in THOR_TARGETS else None
        if name in THOR_TARGETS and target is None:
            event = self.controller.step(action="Done")  # nothing of its kind in view: a no-op
        elif target is not None:
            event = self.controller.step(action=name, objectId=target)
        elif name == "ThrowObject":
            event = self.controller.step(action=name, moveMagnitude=150.0)  # the authors' throw
        elif name.startswith("MoveHeldObject"):
            event = self.controller.step(action=name, moveMagnitude=0.1)
        else:
            event = self.controller.step(action=name)
        success = bool(event.metadata["lastActionSuccess"]) and not (name in THOR_TARGETS and target is None)
        target_type = target and next(o["objectType"] for o in objects if o["objectId"] == target)
        if name in ("PutObject", "DropHandObject", "ThrowObject"):  # what it touched is what it held
            touched, receptacle = (held[0] if held else None), target_type
        else:
            touched, receptacle = target_type, None
        obs, info = self._observe(event, int(action), success, touched if success else None,
                                  receptacle if success else None)
        now = {o["objectType"] for o in event.metadata["inventoryObjects"]}
        reward = float(len(now - self.picked))
        self.picked |= now
        self.steps += 1
        terminated = self.to_pick <= self.picked
        return obs, reward, terminated, self.steps >= self.max_steps and not terminated, info

    def frame(self) -> np.ndarray:
        return self._frame

    def close(self):
        self.controller.stop()


def make_env(name: str, layout_seed: int = 100, world_seed: int = 0, thor_executable=None) -> gym.Env:
    if name == "babyai":
        return BabyAIGoToLocal(layout_seed)
    if name == "teleport":
        return Teleporter()
    if name == "crafter":
        return Crafter(world_seed)
    if name == "thor":
        return Thor(thor_executable)
    raise ValueError(f"unknown environment {name!r}")
