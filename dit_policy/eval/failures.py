"""Why LIBERO pick-and-place episodes fail, read from their "scene" state trajectories.

Each failed episode of a task that moves object `obj` to receptacle `receptacle` (LIBERO's objects of interest:
the analysis knows the task, the policy never did) gets the first class that fits, in this order:

  wrong object   another movable object was displaced more than MOVED while `obj` moved less than STILL
  grasp missed   `obj` was never lifted more than LIFTED above its start
  timed out      `obj` is still in the hand at the end (within HELD of the end effector, lifted)
  placed wrong   `obj` was let go within NEAR (horizontally) of the receptacle, yet LIBERO's check failed
  dropped        `obj` was let go elsewhere (further than NEAR from the receptacle)

The states are `libero_env.embodiment("scene")` rows [T + 1, S] (`EpisodeResult.states`), so every object's
pose is there whichever the task.

Tasks of several goal predicates (libero-goal, libero-10: `classify_goal`) are classified by their first
(on|in O T) predicate whose object did not end within NEAR of its receptacle (T's scene body: the object, or
the fixture whose region T is), as above; when every such object did, or the goal has none, by the first
articulated predicate (open, close, turnon) as "joint untouched" (its joint moved less than JOINT_MOVED) or
"joint short" (it moved, not far enough).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

CLASSES: tuple[str, ...] = ("wrong object", "grasp missed", "timed out", "placed wrong", "dropped",
                            "joint untouched", "joint short")
JOINT_MOVED = 0.01  # m or rad
MOVED = 0.03  # m
STILL = 0.02  # m
LIFTED = 0.03  # m
HELD = 0.06  # m
NEAR = 0.08  # m


def _positions(states: np.ndarray, name: str) -> np.ndarray | None:
    """(T + 1, 3) positions of `name` along a scene trajectory, None if the scene lacks it."""
    from dit_policy.envs import libero_env as le

    slot = np.asarray(states, np.float64)[:, le.scene_slot(name)]  # (T + 1, 8)
    return None if slot[0, 0] < 0.5 else slot[:, 1:4]


def classify(states: np.ndarray, obj: str, receptacle: str) -> str:
    """The failure class (one of CLASSES) of a failed episode's scene trajectory [T + 1, S]."""
    from dit_policy.envs import libero_env as le

    p = _positions(states, obj)
    r = _positions(states, receptacle)
    if p is None or r is None:
        raise ValueError(f"the scene states lack '{obj}' or '{receptacle}'")
    moved = np.linalg.norm(p - p[0], axis=1).max()
    others = [q for n in le.SCENE_OBJECTS if n not in (obj, receptacle) and (q := _positions(states, n)) is not None]
    if moved < STILL and any(np.linalg.norm(q - q[0], axis=1).max() > MOVED for q in others):
        return "wrong object"
    if (p[:, 2] - p[0, 2]).max() < LIFTED:
        return "grasp missed"
    eef = np.asarray(states, np.float64)[-1, :3]
    if np.linalg.norm(eef - p[-1]) < HELD and p[-1, 2] - p[0, 2] > LIFTED:
        return "timed out"
    return "placed wrong" if np.linalg.norm(p[-1, :2] - r[-1, :2]) < NEAR else "dropped"


def _body_of(name: str) -> str | None:
    """The scene object or fixture a goal argument names or whose region it is (None: a table region)."""
    from dit_policy.envs import libero_env as le

    names = [n for n in le.SCENE_OBJECTS + le.SCENE_FIXTURES if name == n or name.startswith(n + "_")]
    return max(names, key=len) if names else None


def _joint_of(name: str) -> str | None:
    from dit_policy.envs import libero_env as le

    base = name[:-len("_region")] if name.endswith("_region") else name
    joints = [j for j in le.SCENE_JOINTS if j.startswith(base) or base.startswith(j.rsplit("_", 1)[0])]
    return joints[0] if joints else None


def classify_goal(states: np.ndarray, goal: Sequence[Sequence[str]]) -> str:
    """The failure class of a failed episode of a task of several goal predicates (see the module doc)."""
    from dit_policy.envs import libero_env as le

    s = np.asarray(states, np.float64)
    for pred in goal:
        if pred[0].lower() not in ("on", "in"):
            continue
        obj, target = pred[1], _body_of(pred[2])
        p = _positions(s, obj)
        if p is None:
            raise ValueError(f"the scene states lack '{obj}'")
        r = _positions(s, target) if target is not None else None
        if r is None or np.linalg.norm(p[-1, :2] - r[-1, :2]) >= NEAR or p[-1, 2] < r[-1, 2] - 0.02:
            return classify(s, obj, target) if r is not None else classify(s, obj, obj)
    j0 = len(le.STATE_NAMES) + len(le.SLOT) * len(le.SCENE_OBJECTS + le.SCENE_FIXTURES)
    for pred in goal:
        if pred[0].lower() in ("open", "close", "turnon", "turnoff"):
            joint = _joint_of(pred[1])
            if joint is not None:
                q = s[:, j0 + le.SCENE_JOINTS.index(joint)]
                return "joint untouched" if np.abs(q - q[0]).max() < JOINT_MOVED else "joint short"
    return "placed wrong"


def failure_report(results: Sequence[Any], tasks: Sequence[str],
                   objects: dict[str, Any]) -> tuple[dict[str, Any], list[str | None]]:
    """({"classes", "per_task": {task: {class: count}}, "total": {class: count}}, per-episode labels (None for
    a success)) of episode results with `states`; `objects`: task -> (object, receptacle), or task -> its goal
    predicates (a list of lists: `classify_goal`)."""
    per_task = {t: dict.fromkeys(CLASSES, 0) for t in tasks}
    labels: list[str | None] = []
    for r in results:
        label = None
        if not r.success:
            if r.states is None:
                raise ValueError("failure analysis needs the episodes' states (keep_states)")
            what = objects[r.env_task]
            label = classify_goal(r.states, what) if isinstance(what, list) else classify(r.states, *what)
            per_task[r.env_task][label] += 1
        labels.append(label)
    total = {c: sum(per_task[t][c] for t in tasks) for c in CLASSES}
    return {"classes": list(CLASSES), "per_task": per_task, "total": total}, labels
