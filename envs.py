"""Environments of the Somniloquy experiments, set up the way the paper uses them.

Every environment here is a gymnasium env whose observation is a dict with an ``image`` (what the world
model sees) and whose ``info["narrator_state"]`` carries the true state the rule-based narrator reads
(never shown to the world model). Narrators live in ``narrators.py``.
"""

import contextlib
import io

import gymnasium as gym
import numpy as np
from minigrid.core.constants import COLOR_TO_IDX, IDX_TO_COLOR, IDX_TO_OBJECT, OBJECT_TO_IDX
from minigrid.envs.babyai.goto import GoToLocal

# Columns of a BabyAI narrator state: agent position, direction, and the object in the cell it faces.
BABYAI_STATE = ("x", "y", "dir", "front_type", "front_color")
GOAL_TYPES = ("key", "ball", "box")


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

    @staticmethod
    def _obs(o) -> dict:
        return {"image": o["image"], "direction": int(o["direction"])}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        with contextlib.redirect_stdout(io.StringIO()):  # minigrid prints "Sampling rejected ..." lines
            o, _ = self.env.reset(seed=self.layout_seed)
        return self._obs(o), {"narrator_state": self._narrator_state()}

    def step(self, action):
        o, _, _, truncated, _ = self.env.step(int(action))  # the mission's reward and termination are dropped
        return self._obs(o), 0.0, False, truncated, {"narrator_state": self._narrator_state()}

    def objects(self) -> list[tuple[str, str]]:
        """(colour, type) of every object in the layout, for the goals the layout can offer."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.env.reset(seed=self.layout_seed)
        grid = self.env.unwrapped.grid
        return [(c.color, c.type) for c in grid.grid if c is not None and c.type in GOAL_TYPES]


def babyai_goal_reached(state: np.ndarray, color: str, obj_type: str) -> np.ndarray:
    """The paper's success test on narrator states (..., 5): facing, hence adjacent to, the named object."""
    return (state[..., 3] == OBJECT_TO_IDX[obj_type]) & (state[..., 4] == COLOR_TO_IDX[color])


def front_object(state_row) -> tuple[str, str] | None:
    """(colour, type) of the goal-type object a narrator state faces, or None."""
    name = IDX_TO_OBJECT[int(state_row[3])]
    return (IDX_TO_COLOR[int(state_row[4])], name) if name in GOAL_TYPES else None


def make_env(name: str, layout_seed: int = 100) -> gym.Env:
    if name == "babyai":
        return BabyAIGoToLocal(layout_seed)
    raise ValueError(f"unknown environment {name!r}")
