"""Multimodal scripted experts for MetaWorld's wall tasks, and the route (mode) classifier of a trajectory.

In `reach-wall-v3`, `push-wall-v3` and `pick-place-wall-v3` a wall (body `wall`: a box centred at
x = 0.10, y = 0.75, z = 0.06 with half-size 0.12 x 0.01 x 0.06) stands between the start (y ~ 0.60-0.65)
and the goal (y ~ 0.85-0.90), both near x = 0. MetaWorld's own experts take one fixed route (reach-wall and
pick-place-wall lift over the wall, push-wall passes its left end). The experts here take one of two routes,
picked at random per episode and both correct under the same instruction:

    left   pass the wall's left end  (x = -0.02) at x = PASS_X["left"]  = -0.09, below the wall's top
    right  pass the wall's right end (x = +0.22) at x = PASS_X["right"] = +0.29, below the wall's top

The two pass points lie symmetrically about the wall's centre, so the mean of the two routes' actions
(`ModeAverageExpert`, what MSE regression learns where the modes overlap) steers the hand (and puck) into
the middle of the wall, where both routes' sideways pulls cancel: it stalls in front of the wall.

Each expert is a function of the observation (39-d MetaWorld state) and its mode, like MetaWorld's: it
chooses a target for the hand from the current phase (grasp -> go to the side -> pass the wall -> go to
the goal) and moves there with a clipped P-controller (`metaworld.policies.policy.move`).

`classify_route(hand_xyz)` labels a trajectory by where the hand first crosses the wall's plane
(y = WALL.y): "over" (the fingertips above the wall's top), else "left" (x < WALL.x_min) or "right"
(x > WALL.x_max), or "none" (it never crosses). It needs only the states, so it labels demos and rollouts
alike. (MetaWorld's own reach-wall and pick-place-wall experts come out "over", its push-wall one "left".)
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WallGeometry:
    """The wall of MetaWorld's v3 wall tasks, in world metres (checked against the MuJoCo model in tests).

    Args:
        x_min, x_max: the wall's left and right ends.
        y: the wall's mid-plane.
        half_thickness: half its extent in y.
        top: its height.
    """

    x_min: float = -0.02
    x_max: float = 0.22
    y: float = 0.75
    half_thickness: float = 0.01
    top: float = 0.12

    @property
    def x_center(self) -> float:
        return 0.5 * (self.x_min + self.x_max)


WALL = WallGeometry()
WALL_TASKS: tuple[str, ...] = ("reach-wall-v3", "push-wall-v3", "pick-place-wall-v3")
MODES: tuple[str, ...] = ("left", "right")  # the routes the experts take
LABELS: tuple[str, ...] = ("left", "right", "over", "none")  # what `classify_route` can say

SIDE_MARGIN = 0.07  # how far beyond a wall end the hand passes (clears the open fingers and a held puck)
PASS_X: dict[str, float] = {"left": WALL.x_min - SIDE_MARGIN, "right": WALL.x_max + SIDE_MARGIN}
FRONT_Y = WALL.y - 0.08  # the hand lines up with a pass point here, in front of the wall
BEYOND_Y = WALL.y + 0.05  # ... and goes to the goal once past this (a held puck clears the wall's back)
HAND_TO_FINGERTIPS = 0.045  # the state's hand position is this far above the fingertips (tcp_center)
X_TOL = 0.02  # close enough to a pass point's x to go past the wall
DRAG_SPEED = 0.75  # push-wall: the largest action component while dragging the puck
HELD_GRIPPER = 0.8  # gripper_dist (state[3]) below this: the fingers are closed (1 = fully open)
# hand height beside the wall (push-wall drags the puck along the table instead)
CRUISE_Z = {"reach-wall-v3": 0.08, "pick-place-wall-v3": 0.10}


def choose_mode(reset_seed: int) -> str:
    """The route of the demo with this reset seed: a fair coin from the seed (so generation is reproducible
    for any worker count), independent of the scene layout the same seed draws."""
    rng = np.random.default_rng([int(reset_seed), 0x57A11])
    return MODES[int(rng.integers(len(MODES)))]


def _move(hand: np.ndarray, target: np.ndarray, p: float) -> np.ndarray:
    """MetaWorld's `move`: a P-controller on the hand position, clipped to the action box."""
    return np.clip(p * (target - hand), -1.0, 1.0)


def _route_target(point: np.ndarray, mode: str, cruise_z: float) -> np.ndarray | None:
    """Where to head to bring `point` (the hand, or a held puck; xyz) past the wall by `mode`: x and y for
    `point`, z for the hand (`cruise_z`); None once `point` is beyond the wall (the goal phase takes over)."""
    if point[1] >= BEYOND_Y:
        return None
    x = PASS_X[mode]
    if abs(point[0] - x) > X_TOL and point[1] < WALL.y:  # line up with the pass point in front of the wall
        return np.array([x, FRONT_Y, cruise_z])
    return np.array([x, BEYOND_Y + 0.03, cruise_z])  # go past the wall's end


class WallExpert:
    """The scripted expert of a wall task that takes the route `mode` ("left" or "right").

    Args:
        task: one of `WALL_TASKS`.
        mode: one of `MODES`.
    """

    def __init__(self, task: str, mode: str) -> None:
        if task not in WALL_TASKS:
            raise ValueError(f"WallExpert has no expert for '{task}', expected one of {list(WALL_TASKS)}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got '{mode}'")
        self.task, self.mode = task, mode

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """obs: the 39-d state -> action [4] float32 (delta xyz, gripper effort)."""
        obs = np.asarray(obs, np.float64)
        hand, puck, goal = obs[:3], obs[4:7], obs[-3:]
        if self.task == "reach-wall-v3":
            target = _route_target(hand, self.mode, CRUISE_Z[self.task])
            return _action(_move(hand, goal if target is None else target, 10.0), 0.0)
        if self.task == "push-wall-v3":
            return self._push(obs, hand, puck, goal)
        return self._pick_place(obs, hand, puck, goal)

    def _push(self, obs: np.ndarray, hand: np.ndarray, puck: np.ndarray, goal: np.ndarray) -> np.ndarray:
        # grasp as MetaWorld's push-wall expert does: above the puck, down onto it, close; then drag it along
        # the table (the hand 3 cm above the resting puck's centre) around the wall by `mode`, then to goal
        grip = puck + np.array([-0.005, 0.0, 0.0])
        if not _held(obs, grip):
            if np.linalg.norm(hand[:2] - grip[:2]) > 0.02:
                return _action(_move(hand, grip + np.array([0.0, 0.0, 0.2]), 10.0), 0.0)
            if abs(hand[2] - grip[2]) > 0.04:  # close only near the puck, or the fingers land on top of it
                effort = 0.6 * (hand[2] - puck[2] <= 0.1)
                return _action(_move(hand, grip + np.array([0.0, 0.0, 0.03]), 10.0), effort)
        target = _route_target(puck, self.mode, goal[2] + 0.03)  # the goal is at the resting puck's height
        if target is not None:
            target = target + (hand - puck) * np.array([1.0, 1.0, 0.0])
        # a dragged puck slips out of the fingers when pulled fast, so the hand drags it at most this fast
        delta = np.clip(_move(hand, goal if target is None else target, 10.0), -DRAG_SPEED, DRAG_SPEED)
        return _action(delta, 0.6)

    def _pick_place(
        self, obs: np.ndarray, hand: np.ndarray, puck: np.ndarray, goal: np.ndarray
    ) -> np.ndarray:
        # grasp as MetaWorld's pick-place-wall expert does, lift to CRUISE_Z, carry the puck around the wall
        # by `mode` below the wall's top, then over the goal and to its height
        grip = puck + np.array([-0.005, 0.0, 0.0])
        if not _held(obs, grip):
            if np.linalg.norm(hand[:2] - grip[:2]) > 0.015:
                return _action(_move(hand, grip + np.array([0.0, 0.0, 0.1]), 10.0), 0.0)
            if abs(hand[2] - grip[2]) > 0.04 and puck[2] < 0.03:
                effort = 0.9 * (hand[2] - puck[2] <= 0.1)
                return _action(_move(hand, grip + np.array([0.0, 0.0, 0.03]), 10.0), effort)
        cruise = CRUISE_Z[self.task]
        if puck[2] < 0.03 and hand[2] < cruise - 0.02:  # lift before moving sideways
            return _action(_move(hand, np.array([hand[0], hand[1], cruise]), 10.0), 0.9)
        target = _route_target(puck, self.mode, cruise)
        if target is None:
            if np.linalg.norm(puck[:2] - goal[:2]) > 0.02:
                target = np.array([goal[0], goal[1], max(hand[2], goal[2])])
            else:
                target = goal
            return _action(_move(hand, target, 10.0), 0.9)
        offset = (hand - puck) * np.array([1.0, 1.0, 0.0])
        return _action(_move(hand, target + offset, 10.0), 0.9)


def _held(obs: np.ndarray, grip: np.ndarray) -> bool:
    """Whether the fingers are closed on the puck: closed (gripper_dist < HELD_GRIPPER) with the puck between
    them. Tolerates the lag of a dragged puck, which the approach's 1.5-2 cm test takes for a lost grasp."""
    return bool(obs[3] < HELD_GRIPPER and np.linalg.norm(obs[:2] - grip[:2]) <= 0.04
                and abs(obs[2] - grip[2]) <= 0.08)


def _action(delta: np.ndarray, grab: float) -> np.ndarray:
    return np.array([*delta, grab], dtype=np.float32)


class RandomRouteExpert:
    """The demo expert of a wall task: `begin(reset_seed)` picks the episode's route (`choose_mode`) and
    returns it; `get_action` then acts as that route's `WallExpert`.

    Args:
        task: one of `WALL_TASKS`.
    """

    def __init__(self, task: str) -> None:
        self._experts = {m: WallExpert(task, m) for m in MODES}
        self.task = task
        self.mode: str | None = None

    def begin(self, reset_seed: int) -> str:
        self.mode = choose_mode(reset_seed)
        return self.mode

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        if self.mode is None:
            raise ValueError(f"RandomRouteExpert({self.task!r}): call begin(reset_seed) before get_action")
        return self._experts[self.mode].get_action(obs)


class ModeAverageExpert:
    """Executes the mean of every route's action from the same state: the controller an MSE regressor
    becomes where the routes' demonstrations overlap. It should fail (see the module doc)."""

    def __init__(self, task: str) -> None:
        self.experts = [WallExpert(task, m) for m in MODES]

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        return np.mean([e.get_action(obs) for e in self.experts], axis=0).astype(np.float32)


def classify_route(hand_xyz: np.ndarray, wall: WallGeometry = WALL) -> str:
    """The route of a trajectory of hand positions [T, 3] (MetaWorld state[:, :3]): where it first crosses
    the wall's plane y = wall.y going forward. "over": the fingertips above the wall's top (or, within the
    wall's span, the hand above it: the only way through there); else "left" / "right": beyond that end of
    the wall; "none": it never crosses (or crosses inside the wall, which the physics forbids). The crossing
    point is interpolated linearly between the two states either side of the plane."""
    xyz = np.asarray(hand_xyz, np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"hand_xyz must be [T, 3], got {tuple(xyz.shape)}")
    ahead = xyz[:, 1] >= wall.y
    hits = np.flatnonzero(ahead[1:] & ~ahead[:-1])
    if hits.size == 0:
        return "none"
    a, b = xyz[hits[0]], xyz[hits[0] + 1]
    w = (wall.y - a[1]) / (b[1] - a[1])  # b[1] > wall.y >= ... > a[1], so no division by zero
    x, z = a[0] + w * (b[0] - a[0]), a[2] + w * (b[2] - a[2])
    if z > wall.top + HAND_TO_FINGERTIPS:
        return "over"
    if x < wall.x_min:
        return "left"
    if x > wall.x_max:
        return "right"
    return "over" if z > wall.top else "none"


def mode_frequencies(labels: Iterable[str]) -> dict[str, float]:
    """label -> fraction of `labels`, over every label `classify_route` can give (zeros included)."""
    counts = Counter(labels)
    n = sum(counts.values())
    unknown = set(counts) - set(LABELS)
    if unknown:
        raise ValueError(f"unknown route labels {sorted(unknown)}, expected some of {list(LABELS)}")
    return {label: (counts[label] / n if n else 0.0) for label in LABELS}


def normalized_entropy(labels: Sequence[str], num_modes: int = len(MODES)) -> float:
    """H(labels) / log(num_modes), in nats over nats: 1 for an even split over `num_modes` routes, 0 for one
    route (or no labels). Labels beyond the experts' routes ("over", "none") count as further outcomes, so a
    policy spreading over more outcomes than the demos can exceed 1."""
    if num_modes < 2:
        raise ValueError(f"num_modes must be >= 2, got {num_modes}")
    counts = np.array(list(Counter(labels).values()), np.float64)
    if counts.sum() == 0:
        return 0.0
    p = counts / counts.sum()
    return float(-(p * np.log(p)).sum() / math.log(num_modes)) + 0.0  # + 0.0: no -0.0 for a single route
