"""PushT (gym-pusht 0.1.8, pymunk): a circular agent pushes a T-shaped block onto a fixed target pose.

Needs `pip install -e ".[pusht]"`; importing this module does not (gym-pusht is imported on first use).

The task: the agent (a kinematic disc of radius 15 px, PD-controlled towards the commanded position at 10 Hz)
pushes the T (a 120 x 30 bar over a 30 x 90 stem) on a 512 x 512 px table with no friction from the floor: the
block moves only while pushed. Success is Diffusion Policy's: the T covers at least 95% of its target pose
(256, 256, pi/4) (`coverage`), checked after every step; an episode ends there or after `MAX_STEPS` steps. The
score of an episode is its maximum coverage.

State layouts (both real-robot observations: the agent's position and the block's pose; the goal is fixed, so
nothing else is needed):
    pose        5-D [agent_x, agent_y, block_x, block_y, block_angle] (angle in [0, 2 pi)), embodiment "pusht":
                gym-pusht's state and the `state` of Diffusion Policy's `pusht_cchi_v7_replay.zarr`, as
                `dit-data convert zarr` writes it
    keypoints   18-D [agent_x, agent_y, kp0_x, kp0_y, ..., kp7_x, kp7_y], embodiment "pusht_keypoints": the T's 8
                corners (gym-pusht's `get_keypoints` order, LeRobot's `observation.environment_state`); no
                angle wrap-around, the default of generated demos
Actions: the commanded agent position [target_x, target_y] in px (absolute, [0, 512]).
Camera "top": the top-down view, 96 px for pixel policies as in Diffusion Policy (any size renders).

Reset seeds: gym-pusht's own reset (agent and block uniformly placed, block angle uniform) under
`np_random(seed)`. Demo seeds are `episode_seed("train", ...)` < EVAL_SEED_BASE, evaluation seeds above it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import layouts

TASK = "push_t"
GOAL_POSE = np.array([256.0, 256.0, math.pi / 4])  # x, y, angle of the target pose
SUCCESS_COVERAGE = 0.95
MAX_STEPS = 300
FPS = 10.0
AGENT_RADIUS = 15.0
CAMERAS: tuple[str, ...] = ("top",)
IMAGE_SIZE = 96  # Diffusion Policy's observation size
# the T's outline in the block frame (the union of gym-pusht's two boxes, scale 30), counter-clockwise
OUTLINE = np.array([(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], float)
T_AREA = 120.0 * 30.0 + 30.0 * 90.0

STATE_LAYOUTS: tuple[str, ...] = ("pose", "keypoints")
DEFAULT_LAYOUT = "keypoints"
ACTION_NAMES = ["target_x", "target_y"]
_POSE_NAMES = ["agent_x", "agent_y", "block_x", "block_y", "block_angle"]
_KP_NAMES = ["agent_x", "agent_y"] + [f"kp{i}_{a}" for i in range(8) for a in "xy"]
_NAMES = {"pose": ("pusht", _POSE_NAMES), "keypoints": ("pusht_keypoints", _KP_NAMES)}

TRAIN_SEEDS_PER_SLOT = 100_000
EVAL_SEED_BASE = 100 * TRAIN_SEEDS_PER_SLOT  # 10,000,000: every demo seed is below, every eval seed above


def check_layout(layout: str) -> str:
    return layouts.check_layout(layout, STATE_LAYOUTS, "PushT")


def embodiment(layout: str = DEFAULT_LAYOUT) -> dict[str, Any]:
    """The embodiment spec of a state layout (name, dims, names, fps, action space)."""
    name, state_names = _NAMES[check_layout(layout)]
    return {"name": name, "state_dim": len(state_names), "action_dim": 2, "state_names": list(state_names),
            "action_names": list(ACTION_NAMES), "fps": FPS, "action_space": "absolute agent position (px)"}


def layout_of(name: str) -> str:
    """The state layout of embodiment `name`; ValueError for another robot's."""
    return layouts.layout_of(name, STATE_LAYOUTS, embodiment, "PushT")


def episode_seed(split: str, seed: int, episode: int) -> int:
    """Reset seed of demo ("train") or evaluation ("eval") `episode` under dataset/eval seed `seed` in [0, 100)."""
    if split not in ("train", "eval"):
        raise ValueError(f"split must be 'train' or 'eval', got '{split}'")
    if not 0 <= seed < 100 or not 0 <= episode < TRAIN_SEEDS_PER_SLOT:
        raise ValueError(f"seed must be in [0, 100) and episode in [0, {TRAIN_SEEDS_PER_SLOT}), got {seed=} {episode=}")
    return (EVAL_SEED_BASE if split == "eval" else 0) + seed * TRAIN_SEEDS_PER_SLOT + episode


# --- geometry (no simulator needed) ---------------------------------------------------------------------


def rotate(angle: float, points: np.ndarray) -> np.ndarray:
    """Points [..., 2] rotated by `angle` (radians, counter-clockwise in pymunk's frame)."""
    c, s = math.cos(angle), math.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def outline(pose: Sequence[float]) -> np.ndarray:
    """The T's outline [8, 2] in world px at `pose` (x, y, angle)."""
    return rotate(float(pose[2]), OUTLINE) + np.asarray(pose[:2], float)


@functools.cache
def _goal_polygon():
    import shapely.geometry as sg

    return sg.Polygon(outline(GOAL_POSE))


def coverage(pose: Sequence[float]) -> float:
    """Fraction of the target pose's area the T covers at `pose` (gym-pusht's `info["coverage"]`)."""
    import shapely.geometry as sg

    return float(sg.Polygon(outline(pose)).intersection(_goal_polygon()).area / T_AREA)


@functools.cache
def local_keypoints() -> np.ndarray:
    """gym-pusht's 8 keypoints [8, 2] in the block frame, in `get_keypoints` order (the two boxes' vertices as
    pymunk stores them)."""
    import pymunk
    from gym_pusht.envs.pusht import PushTEnv

    body, shapes = PushTEnv.add_tee(pymunk.Space(), (0, 0), 0)
    return np.array([tuple(v) for shape in shapes for v in shape.get_vertices()], float)


def keypoints(pose: Sequence[float]) -> np.ndarray:
    """gym-pusht's keypoints [8, 2] of the T at `pose`."""
    return rotate(float(pose[2]), local_keypoints()) + np.asarray(pose[:2], float)


def pose_from_keypoints(kp: np.ndarray) -> np.ndarray:
    """The block pose (x, y, angle in [0, 2 pi)) whose keypoints fit `kp` [8, 2] best (least squares)."""
    local = local_keypoints()
    lc, kc = local - local.mean(0), kp - kp.mean(0)
    angle = math.atan2(float(np.sum(lc[:, 0] * kc[:, 1] - lc[:, 1] * kc[:, 0])), float(np.sum(lc * kc)))
    xy = kp.mean(0) - rotate(angle, local.mean(0))
    return np.array([xy[0], xy[1], angle % (2 * math.pi)])


def poses(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(agent xy [T, 2], block pose [T, 3]) of states [T, S] of either layout (by their width)."""
    states = np.asarray(states, np.float64)
    if states.shape[-1] == 5:
        return states[:, :2], states[:, 2:5]
    if states.shape[-1] == 18:
        return states[:, :2], np.stack([pose_from_keypoints(s[2:].reshape(8, 2)) for s in states])
    raise ValueError(f"PushT states are 5-D (pose) or 18-D (keypoints), got {states.shape[-1]}-D")


# --- routes: which side of the T the agent first pushes -------------------------------------------------

ROUTE_MODES: tuple[str, ...] = ("left", "right")  # the side of the T's axis the first contact is on
ROUTE_LABELS: tuple[str, ...] = ("left", "right", "none")  # none: the agent never touched the T
CONTACT_MARGIN = 2.0  # px beyond the agent's radius that still counts as touching


def classify_route(states: np.ndarray) -> str:
    """The route of a trajectory [T, S]: the side of the T's symmetry axis (block frame x < 0: left) of the
    point where the agent first touches it, "none" if it never does."""
    import shapely.geometry as sg

    agent, block = poses(states)
    for a, p in zip(agent, block):
        poly = sg.Polygon(outline(p))
        if poly.exterior.distance(sg.Point(*a)) <= AGENT_RADIUS + CONTACT_MARGIN or poly.contains(sg.Point(*a)):
            near = poly.exterior.interpolate(poly.exterior.project(sg.Point(*a)))
            local = rotate(-float(p[2]), np.array([near.x, near.y]) - p[:2])
            return "left" if local[0] < 0 else "right"
    return "none"


def route_entropy(labels: Sequence[str]) -> float:
    """H(labels) / log 2 over the routes given: 1 is an even split between both sides, 0 one side only (wall3's
    `normalized_entropy`, over PushT's two routes)."""
    from dit_policy.envs.metaworld_wall import normalized_entropy

    return normalized_entropy(labels, len(ROUTE_MODES))


# --- the simulator ----------------------------------------------------------------------------------------


def make_env():
    """A gym-pusht PushTEnv with state observations (rgb_array rendering)."""
    try:
        from gym_pusht.envs.pusht import PushTEnv
    except ImportError as e:
        raise ImportError(f"the PushT suite needs gym-pusht: pip install -e \".[pusht]\" ({e})") from None
    return PushTEnv(obs_type="state", render_mode="rgb_array")


def env_pose(env) -> np.ndarray:
    """(x, y, angle in [0, 2 pi)) of the env's block."""
    b = env.block
    return np.array([b.position.x, b.position.y, b.angle % (2 * math.pi)])


def state(env, layout: str = DEFAULT_LAYOUT) -> np.ndarray:
    """The env's state in `layout`, float32."""
    agent = np.array(tuple(env.agent.position), np.float64)
    if layout == "pose":
        return np.concatenate([agent, env_pose(env)]).astype(np.float32)
    from gym_pusht.envs.pusht import PushTEnv

    kp = PushTEnv.get_keypoints(env._block_shapes)  # (8, 2)
    return np.concatenate([agent, kp.reshape(-1)]).astype(np.float32)


def reset(env, seed: int, layout: str = DEFAULT_LAYOUT) -> np.ndarray:
    env.reset(seed=int(seed))
    return state(env, layout)


def step(env, action: np.ndarray, layout: str = DEFAULT_LAYOUT) -> tuple[np.ndarray, bool, float]:
    """One 10 Hz step towards `action` [2] (px, clipped to the table): (state, success, coverage)."""
    a = np.clip(np.asarray(action, np.float64).reshape(2), 0.0, 512.0)
    _, _, terminated, _, info = env.step(a)
    return state(env, layout), bool(terminated), float(info["coverage"])


class PushTRenderer:
    """`render()` -> {"top": uint8 [size, size, 3]}: gym-pusht's drawing (target in green, the T, the agent);
    `marker=True` adds the last commanded position (for videos)."""

    def __init__(self, env, cameras: Sequence[str], size: int = IMAGE_SIZE, marker: bool = False) -> None:
        bad = [c for c in cameras if c not in CAMERAS]
        if bad:
            raise ValueError(f"unknown PushT camera(s) {bad}, expected some of {list(CAMERAS)}")
        self.env, self.cameras, self.size, self.marker = env, list(cameras), int(size), marker

    def render(self) -> dict[str, np.ndarray]:
        image = self.env._get_img(self.env._draw(), width=self.size, height=self.size, render_action=self.marker)
        return {cam: np.ascontiguousarray(image) for cam in self.cameras}

    def close(self) -> None:
        pass


class PushTBackend:
    """The evaluation runner's env backend (`dit_policy.envs.backend`) for one state layout."""

    def __init__(self, layout: str = DEFAULT_LAYOUT) -> None:
        self.layout = check_layout(layout)

    def make_env(self, task: str):
        if task != TASK:
            raise ValueError(f"unknown PushT task '{task}', expected '{TASK}'")
        return make_env()

    def reset(self, env, seed: int) -> np.ndarray:
        return reset(env, seed, self.layout)

    def step(self, env, action: np.ndarray) -> tuple[np.ndarray, bool]:
        s, ok, _ = step(env, action, self.layout)
        return s, ok

    def make_renderer(self, env, cameras: list[str], size: int) -> PushTRenderer:
        return PushTRenderer(env, cameras, size)
