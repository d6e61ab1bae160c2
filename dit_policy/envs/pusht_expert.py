"""The scripted PushT expert: a push planner that tries candidate pushes in a copy of the physics.

Each decision (`PushPlanner.best_push`) tries a fixed set of pushes (`candidates`: 3 contact points on each
edge of the T's outline x 3 directions about the edge's inward normal x 5 lengths of 6-60 px, or 4 of 2-16 px
once the T is within `NEAR` of the target). Each is simulated from the current block pose in a private
pymunk space built like gym-pusht's (the same bodies, PD gains, 10 physics substeps per step, no floor
friction), the agent starting at rest just outside the contact point, and scored by the mean distance of the
T's 8 corners to the target's (`corner_error`; near the target, by the uncovered fraction of it: `error`).
The best push that lowers that error is executed: the agent
goes to the contact point (straight, or around the T on a circle when the straight line would hit it, at
most `APPROACH_PX` per step), then pushes at `PUSH_PX` per step. The planner is deterministic (the same
state gives the same push: an imitable expert); which side of the T it pushes from first varies with the
start (the routes of `pusht_env.classify_route`).

`PushTExpertPolicy` is the planner behind the policy interface (`dit-eval --policy expert --suite pusht`):
one planner per episode (its queue of commanded positions), keyed by the episode's generator (the runner
passes one per episode).
"""

from __future__ import annotations

import functools
import math
import weakref
from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import pusht_env as pe

KP, KV, DT, SUBSTEPS = 100.0, 20.0, 0.01, 10  # gym-pusht's PD gains, physics step and substeps per env step
PUSH_PX = 10.0  # px per env step while pushing
APPROACH_PX = 50.0  # at most this far per env step while moving to a contact point
STANDOFF = pe.AGENT_RADIUS + 4.0  # agent centre this far outside the contact point before a push
OVERSHOOT = 8.0  # the commanded push goes this far beyond its length (the agent lags its target)
NEAR = 12.0  # corner error (px) below which the candidate pushes are the short ones
LONG_PUSHES = (6.0, 12.0, 24.0, 40.0, 60.0)
SHORT_PUSHES = (2.0, 4.0, 8.0, 16.0)
CONTACTS = (0.15, 0.5, 0.85)  # where along each outline edge a push may start
TURNS = (-0.4, 0.0, 0.4)  # push directions: the edge's inward normal turned by these (rad)
RANDOM_FALLBACK = 64  # random pushes tried when no fixed candidate helps
GOAL_CORNERS = pe.outline(pe.GOAL_POSE)


def corner_error(pose: Sequence[float]) -> float:
    """Mean distance (px) of the T's outline corners at `pose` to the target pose's."""
    return float(np.mean(np.linalg.norm(pe.outline(pose) - GOAL_CORNERS, axis=1)))


def error(pose: Sequence[float], near: bool) -> float:
    """What a push should lower: `corner_error`, or once `near` the target the uncovered fraction of it (the
    corners' mean distance stops tracking coverage within a few px: 2.4-2.9 px left 6-7% uncovered)."""
    return 1.0 - pe.coverage(pose) if near else corner_error(pose)


def _edges() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(start, end, outward unit normal) of each outline edge, in the block frame (OUTLINE is counter-clockwise)."""
    out = []
    for i in range(len(pe.OUTLINE)):
        a, b = pe.OUTLINE[i], pe.OUTLINE[(i + 1) % len(pe.OUTLINE)]
        t = (b - a) / np.linalg.norm(b - a)
        out.append((a, b, np.array([t[1], -t[0]])))
    return out


EDGES = _edges()


class PushSim:
    """A private pymunk space with gym-pusht's walls, agent and T, for trying pushes."""

    def __init__(self) -> None:
        import pymunk
        from gym_pusht.envs.pusht import PushTEnv

        self.space = pymunk.Space()
        self.space.gravity = 0, 0
        self.space.damping = 0.0  # gym-pusht's: no velocity carries over a physics step (quasi-static)
        walls = [((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))]
        self.space.add(*[PushTEnv.add_segment(self.space, a, b, 2) for a, b in walls])
        self.agent = PushTEnv.add_circle(self.space, (256, 400), 15)
        self.block, _ = PushTEnv.add_tee(self.space, (256, 300), 0)

    def push(self, pose: np.ndarray, start: np.ndarray, direction: np.ndarray, length: float) -> np.ndarray:
        """The block pose after the agent, at rest at `start`, is driven `length` px along `direction`."""
        self.agent.position, self.agent.velocity = (float(start[0]), float(start[1])), (0.0, 0.0)
        self.block.angle = float(pose[2])  # before the position: setting the angle turns the T about its centre
        self.block.position = (float(pose[0]), float(pose[1]))  # of mass, moving its origin (gym-pusht's pose)
        self.block.velocity, self.block.angular_velocity = (0.0, 0.0), 0.0
        for target in push_targets(start, direction, length):
            for _ in range(SUBSTEPS):
                p, v = self.agent.position, self.agent.velocity
                self.agent.velocity = (v.x + (KP * (target[0] - p.x) - KV * v.x) * DT,
                                       v.y + (KP * (target[1] - p.y) - KV * v.y) * DT)
                self.space.step(DT)
        return np.array([self.block.position.x, self.block.position.y, self.block.angle])


def push_targets(start: np.ndarray, direction: np.ndarray, length: float) -> list[np.ndarray]:
    """The commanded positions of one push: `PUSH_PX` per step to `length + OVERSHOOT`, held for 2 steps."""
    total = length + OVERSHOOT
    n = int(math.ceil(total / PUSH_PX))
    return [start + direction * min(k * PUSH_PX, total) for k in range(1, n + 1)] + [start + direction * total] * 2


def approach(agent: np.ndarray, pose: np.ndarray, goal: np.ndarray) -> list[np.ndarray]:
    """Commanded positions from `agent` to `goal` that keep clear of the T at `pose`: straight if the line
    misses it (inflated by the agent's radius), else out to and along a circle around it."""
    import shapely.geometry as sg

    keep_out = sg.Polygon(pe.outline(pose)).buffer(pe.AGENT_RADIUS + 2.0)
    way = [goal]
    if keep_out.intersects(sg.LineString([agent, goal])):
        centre = pe.rotate(float(pose[2]), np.array([0.0, 45.0])) + pose[:2]  # the T's centre of mass
        radius = 80.0 + pe.AGENT_RADIUS + 8.0  # beyond the T's farthest corner from it (~78 px)
        a0 = math.atan2(agent[1] - centre[1], agent[0] - centre[0])
        a1 = math.atan2(goal[1] - centre[1], goal[0] - centre[0])
        da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
        arc = [centre + radius * np.array([math.cos(a0 + da * k / 8), math.sin(a0 + da * k / 8)]) for k in range(9)]
        way = [np.clip(q, 25.0, 487.0) for q in arc] + [goal]
    targets, cur = [], np.asarray(agent, float)
    for w in way:
        n = max(1, int(math.ceil(np.linalg.norm(w - cur) / APPROACH_PX)))
        targets += [cur + (w - cur) * k / n for k in range(1, n + 1)]
        cur = w
    return targets


@functools.cache
def candidates(near: bool) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, float], ...]:
    """The candidate pushes in the block frame, (contact, outward normal, direction, length): `CONTACTS` points
    along each outline edge x the inward normal turned by each of `TURNS` x the lengths (`SHORT_PUSHES` once
    `near` the target, else `LONG_PUSHES`)."""
    lengths = SHORT_PUSHES if near else LONG_PUSHES
    return tuple((a + u * (b - a), n, pe.rotate(turn, -n), length)
                 for a, b, n in EDGES for u in CONTACTS for turn in TURNS for length in lengths)


def random_candidates(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """`n` random pushes (a point anywhere along an edge, a turn within +-0.5 rad, any length): the fallback
    when no fixed candidate lowers the error (a local minimum of it)."""
    out = []
    for _ in range(n):
        a, b, normal = EDGES[int(rng.integers(len(EDGES)))]
        out.append((a + rng.uniform(0.05, 0.95) * (b - a), normal, pe.rotate(rng.uniform(-0.5, 0.5), -normal),
                    float(rng.choice(SHORT_PUSHES + LONG_PUSHES))))
    return out


class PushPlanner:
    """One episode's planner: `act(agent_xy, block_pose)` -> the next commanded position [2]. The fixed
    candidates make it deterministic (the same state, the same push: an imitable expert); only in a local
    minimum of the error does it try `RANDOM_FALLBACK` random pushes, from its own `seed`."""

    def __init__(self, seed: int = 0) -> None:
        self.sim = PushSim()
        self.rng = np.random.default_rng(seed)
        self.queue: list[np.ndarray] = []

    def best_push(self, pose: np.ndarray, pushes: Sequence[tuple]) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(start, direction, length) in world px of the push of `pushes` (block frame, as `candidates`) that
        lowers `error` most (the first of equals), None if none lowers it."""
        near = corner_error(pose) < NEAR
        best, best_err = None, error(pose, near)
        for contact, normal, d, length in pushes:
            start = pe.rotate(float(pose[2]), contact + normal * STANDOFF) + pose[:2]
            if not (20.0 < start[0] < 492.0 and 20.0 < start[1] < 492.0):
                continue
            direction = pe.rotate(float(pose[2]), d)
            e = error(self.sim.push(pose, start, direction, length), near)
            if e < best_err - 1e-9:
                best, best_err = (start, direction, length), e
        return best

    def act(self, agent: np.ndarray, pose: np.ndarray) -> np.ndarray:
        if not self.queue:
            push = (self.best_push(pose, candidates(corner_error(pose) < NEAR))
                    or self.best_push(pose, random_candidates(self.rng, RANDOM_FALLBACK)))
            if push is None:  # nothing helps: stay, and try new random pushes next step
                return np.asarray(agent, np.float32)
            start, direction, length = push
            self.queue = approach(np.asarray(agent, float), pose, start) + push_targets(start, direction, length)
        return self.queue.pop(0).astype(np.float32)


def rollout(env, seed: int, layout: str = pe.DEFAULT_LAYOUT, max_steps: int = pe.MAX_STEPS,
            extra_steps: int = 0, renderer: Any = None) -> dict[str, Any]:
    """The expert from reset seed `seed`: {"state" [T, S], "action" [T, 2], "success_step" (or None),
    "max_coverage", "frames" {camera: [T, h, w, 3]}}; frame t shows state t (rendered before action t)."""
    state = pe.reset(env, seed, layout)
    planner = PushPlanner(seed)
    states, actions, frames = [], [], {c: [] for c in (renderer.cameras if renderer else ())}
    success_step, best = None, pe.coverage(pe.env_pose(env))
    for t in range(max_steps):
        if renderer is not None:
            for cam, image in renderer.render().items():
                frames[cam].append(image)
        action = planner.act(np.array(tuple(env.agent.position)), pe.env_pose(env))
        states.append(state)
        actions.append(action)
        state, ok, cov = pe.step(env, action, layout)
        best = max(best, cov)
        if ok and success_step is None:
            success_step = t
        if success_step is not None and t >= success_step + extra_steps:
            break
    return {"state": np.stack(states), "action": np.stack(actions).astype(np.float32), "success_step": success_step,
            "max_coverage": best, "frames": {c: np.stack(v) for c, v in frames.items() if v}}


class PushTExpertPolicy:
    """The push planner behind `predict_action_chunk` (To = H = Ta = 1), for both state layouts. Each episode
    gets its own planner, seeded from the episode's generator on its first step."""

    obs_horizon: int = 1
    action_horizon: int = 1
    action_exec: int = 1

    def __init__(self) -> None:
        self.embodiment_names = [pe.embodiment(layout)["name"] for layout in pe.STATE_LAYOUTS]
        self.action_dim = 2
        self._planners: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def predict_action_chunk(self, obs: dict[str, Any], instruction: list[str],
                             generator: Sequence[Any] | None = None) -> Any:
        import torch

        state = obs["state"]
        if state.ndim != 3 or state.shape[0] != len(instruction):
            raise ValueError(f"obs['state'] must be [B, To, S] with B = {len(instruction)}, got {tuple(state.shape)}")
        if generator is None or len(generator) != len(instruction):
            raise ValueError("PushTExpertPolicy needs generator= (one per episode: its planner's key and seed)")
        agent, pose = pe.poses(state[:, -1].detach().cpu().numpy())  # (B, 2), (B, 3)
        out = np.zeros((len(instruction), 1, 2), np.float32)  # (B, 1, A)
        for b, g in enumerate(generator):
            if g not in self._planners:
                self._planners[g] = PushPlanner(int(torch.randint(2**31 - 1, (1,), generator=g)))
            out[b, 0] = self._planners[g].act(agent[b], pose[b])
        return torch.from_numpy(out)
