"""What a LIBERO expert knows of its task beyond the state, measured once in a private env, and how it reads a
task-independent "scene" state (`libero_env.embodiment("scene")`).

`scene_of(state)` parses a flat "scene" state into a `Scene` (the end effector, every present object's and
fixture's pose, every articulated joint's position). `geometry_of(lenv, goal)` measures the task's `Geometry`:
each object's collision-box corners in its own frame; each goal region site's centre, the surface an object is
set on there and a container's rim; each drawer's handle bar; each knob's grip. Every point is an `Anchor`:
fixed to a scene body (and the slide joint of its drawer, if any), so `Anchor.at(scene)` finds it from a state
alone, wherever the layout put that body and however far the drawer is open. The experts
(`libero_goal_expert`, `libero_skills`) act on these two and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from dit_policy.envs import libero_env as le
from dit_policy.envs import libero_expert as lx

SURFACE_TOL = 0.02  # m a surface may lie above its region site and still be the one the site marks
RIM_REACH = 0.03  # m beyond a region's box where a container's walls still count as its rim


class Scene(NamedTuple):
    """The poses (x y z w quaternions) and joint positions of a "scene" state."""

    eef_pos: np.ndarray  # (3,)
    eef_quat: np.ndarray  # (4,)
    gripper: np.ndarray  # (2,) finger qpos
    poses: dict[str, tuple[np.ndarray, np.ndarray]]  # scene object or fixture -> (pos (3,), quat (4,))
    joints: dict[str, float]  # SCENE_JOINTS name -> qpos


def scene_of(state: np.ndarray) -> Scene:
    """The `Scene` of a flat "scene" state (`libero_env.embodiment("scene")`, 264-D)."""
    s = np.asarray(state, np.float64)
    names = le.SCENE_OBJECTS + le.SCENE_FIXTURES
    poses = {}
    for name in names:
        slot = s[le.scene_slot(name)]
        if slot[0] > 0.5:
            poses[name] = (slot[1:4], slot[4:8])
    j0 = len(le.STATE_NAMES) + len(le.SLOT) * len(names)
    joints = dict(zip(le.SCENE_JOINTS, (float(q) for q in s[j0:j0 + len(le.SCENE_JOINTS)])))
    return Scene(s[0:3], lx._quat_of_axis_angle(s[3:6]), s[6:8], poses, joints)


@dataclass(frozen=True)
class Anchor:
    """A point fixed to a scene body: `local` in the body's frame with its slide `joint` (if any) at qpos 0."""

    body: str | None  # a SCENE_OBJECTS / SCENE_FIXTURES name; None: fixed in the world
    local: np.ndarray  # (3,)
    joint: str | None = None
    axis: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) the slide axis, body frame

    def at(self, scene: Scene) -> np.ndarray:
        """World position (3,) in `scene`."""
        local = self.local + (scene.joints[self.joint] * self.axis if self.joint else 0.0)
        if self.body is None:
            return np.array(local, np.float64)
        pos, quat = scene.poses[self.body]
        return pos + lx._rotate(quat, local)

    def direction(self, scene: Scene) -> np.ndarray:
        """The slide axis (3,) in the world (zeros without a joint)."""
        if self.body is None or self.joint is None:
            return np.array(self.axis, np.float64)
        return lx._rotate(scene.poses[self.body][1], self.axis)


@dataclass
class Site:
    """A goal region: its centre, the surface an object is set on there, its half sizes, its kind."""

    centre: Anchor
    surface: Anchor
    rim: Anchor  # the highest point of a container's walls about the region (= surface for an "on" region)
    size: np.ndarray  # (3,) LIBERO's half sizes
    inside: bool  # a container's interior (a drawer, the microwave): lowered into, not onto
    joint: str | None  # the slide joint that opens the container it lies in


@dataclass
class Knob:
    """A turning knob: its axis point, its grip bar's direction (in its carrier's frame, the knob at qpos 0),
    the sign of its joint axis in world z, and its grip's top above the axis point."""

    axis: Anchor
    bar: np.ndarray  # (3,)
    sign: float
    top: float


@dataclass
class Geometry:
    """What the expert knows of a task beyond the state: shapes and offsets, fixed per task."""

    points: dict[str, np.ndarray]  # object -> (n, 3) collision-box corners in its body frame
    sites: dict[str, Site]  # region site name -> Site
    handles: dict[str, Anchor]  # slide joint -> its handle bar's centre
    knobs: dict[str, Knob]  # knob joint -> its Knob
    base: np.ndarray  # (3,) the robot's base position


def _chain(model, body: int, roots: dict[int, str]) -> tuple[str | None, int | None]:
    """(scene slot carrying `body`, the slide joint on the way up to it) for a body id."""
    joint = None
    b = body
    while b != 0 and b not in roots:
        for j in range(model.njnt):
            if model.jnt_bodyid[j] == b and model.joint(j).name in le.SCENE_JOINTS and model.jnt_type[j] == 2:
                joint = j
        b = model.body_parentid[b]
    return roots.get(b), joint


def _anchor(lenv: le.LiberoEnv, body: int, point: np.ndarray, roots: dict[int, str]) -> Anchor:
    """The Anchor of world `point` moving with body id `body`."""
    model, data = lenv.env.sim.model._model, lenv.env.sim.data._data
    slot, joint = _chain(model, body, roots)
    if slot is None:
        return Anchor(None, np.array(point, np.float64))
    rid = next(k for k, v in roots.items() if v == slot)
    inv = lx._quat_conj(scene_pose_of(data, roots, slot))
    local = lx._rotate(inv, np.asarray(point) - data.xpos[rid])
    if joint is None:
        return Anchor(slot, local)
    axis_world = data.xmat[model.jnt_bodyid[joint]].reshape(3, 3) @ model.jnt_axis[joint]
    axis = lx._rotate(inv, axis_world)
    q = float(data.qpos[model.jnt_qposadr[joint]])
    return Anchor(slot, local - q * axis, model.joint(joint).name, axis)


def _geom_boxes(model, data, bodies: set[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """World axis-aligned (low (3,), high (3,)) boxes of the collision geoms of `bodies`."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    out = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] not in bodies or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
            continue
        corners = data.geom_xpos[g] + (model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]) @ \
            data.geom_xmat[g].reshape(3, 3).T  # (8, 3)
        out.append((corners.min(0), corners.max(0)))
    return out


def _subtree(model, root: int) -> set[int]:
    out = {root}
    for b in range(model.nbody):
        c = b
        while c not in (0, root):
            c = model.body_parentid[c]
        if c == root:
            out.add(b)
    return out


def geometry_of(lenv: le.LiberoEnv, goal: list[list[str]]) -> Geometry:
    """Measure the `Geometry` of `lenv`'s task (its goal predicates `goal`) in its current, settled state."""
    e = lenv.env.env
    model, data = e.sim.model._model, e.sim.data._data
    bodies = {**e.objects_dict, **e.fixtures_dict}
    roots = {e.sim.model.body_name2id(bodies[n].root_body): n for n in le.SCENE_OBJECTS + le.SCENE_FIXTURES
             if n in bodies}
    points = {n: lx.object_points(lenv, n) for n in e.objects_dict if n in le.SCENE_OBJECTS}
    sites: dict[str, Site] = {}
    for pred in goal:
        name = pred[-1]
        if name not in e.object_sites_dict or name in sites:
            continue
        sid = e.sim.model.site_name2id(name)
        body = int(model.site_bodyid[sid])
        centre = np.array(data.site_xpos[sid])
        slot, joint = _chain(model, body, roots)
        tree = _subtree(model, body if joint is not None else (next(
            (k for k, v in roots.items() if v == slot), body)))
        boxes = _geom_boxes(model, data, tree)
        tops = [hi[2] for lo, hi in boxes
                if lo[0] <= centre[0] <= hi[0] and lo[1] <= centre[1] <= hi[1] and hi[2] <= centre[2] + SURFACE_TOL]
        surface = np.array([centre[0], centre[1], max(tops) if tops else centre[2]])
        half = np.abs(np.asarray(e.object_sites_dict[name].size, np.float64))[:2] + RIM_REACH
        walls = [hi[2] for lo, hi in boxes if np.all(lo[:2] <= centre[:2] + half) and np.all(hi[:2] >= centre[:2] - half)]
        inside = pred[0] == "in"
        rim = np.array([centre[0], centre[1], max([surface[2], *walls]) if inside else surface[2]])
        sites[name] = Site(_anchor(lenv, body, centre, roots), _anchor(lenv, body, surface, roots),
                           _anchor(lenv, body, rim, roots),
                           np.asarray(e.object_sites_dict[name].size, np.float64), inside,
                           model.joint(joint).name if joint is not None else None)
    handles = {}
    for j in range(model.njnt):
        name = model.joint(j).name
        if name not in le.SCENE_JOINTS or model.jnt_type[j] != 2:
            continue
        h = _handle(model, data, int(model.jnt_bodyid[j]))
        if h is not None:
            handles[name] = _anchor(lenv, int(model.jnt_bodyid[j]), h, roots)
    knobs = {}
    for j in range(model.njnt):
        name = model.joint(j).name
        if name in le.SCENE_JOINTS and model.jnt_type[j] == 3 and "button" in name:
            b = int(model.jnt_bodyid[j])
            axis_pt = np.array(data.xpos[b]) + data.xmat[b].reshape(3, 3) @ model.jnt_pos[j]
            anchor = _anchor(lenv, b, axis_pt, roots)
            quat = scene_pose_of(data, roots, anchor.body)
            bar = lx._rotate(lx._quat_conj(quat), _knob_bar(model, data, b))
            sign = float(np.sign((data.xmat[b].reshape(3, 3) @ model.jnt_axis[j])[2]) or 1.0)
            knobs[name] = Knob(anchor, bar, sign, _knob_top(model, data, b))
    return Geometry(points, sites, handles, knobs, np.asarray(e.robots[0].base_pos, np.float64))


def _handle(model, data, drawer: int) -> np.ndarray | None:
    """The centre (3,) of the drawer's handle bar: the geom of the drawer body that sticks out furthest along its
    opening direction, among the small ones (None without one)."""
    j = next(j for j in range(model.njnt) if model.jnt_bodyid[j] == drawer)
    pull = -(data.xmat[drawer].reshape(3, 3) @ model.jnt_axis[j])  # opening moves qpos negative
    boxes = _geom_boxes(model, data, {drawer})
    centres = np.array([(lo + hi) / 2 for lo, hi in boxes])
    small = [k for k, (lo, hi) in enumerate(boxes) if (hi - lo).max() < 0.12]
    if not small:
        return None
    return centres[max(small, key=lambda k: float(centres[k] @ pull))].copy()


def scene_pose_of(data, roots: dict[int, str], slot: str | None) -> np.ndarray:
    """The x y z w quaternion of scene slot `slot`'s root body (identity for None)."""
    if slot is None:
        return np.array([0.0, 0.0, 0.0, 1.0])
    rid = next(k for k, v in roots.items() if v == slot)
    w, x, y, z = data.xquat[rid]
    return np.array([x, y, z, w])


def _knob_boxes(model, data, body: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The boxes of a knob's grip: its geoms that stand above its disc (the lowest-topped ones)."""
    boxes = _geom_boxes(model, data, {body})
    disc = min(hi[2] for lo, hi in boxes)
    return [(lo, hi) for lo, hi in boxes if hi[2] > disc + 0.01] or boxes


def _knob_bar(model, data, body: int) -> np.ndarray:
    """The world direction (3,) of a knob's grip bar: the longer horizontal side of its grip's boxes."""
    boxes = _knob_boxes(model, data, body)
    lo = np.min([b[0] for b in boxes], 0)
    hi = np.max([b[1] for b in boxes], 0)
    return np.array([1.0, 0.0, 0.0]) if hi[0] - lo[0] >= hi[1] - lo[1] else np.array([0.0, 1.0, 0.0])


def _knob_top(model, data, body: int) -> float:
    """Height (m) of the knob grip's top above the knob joint's origin."""
    j = next(j for j in range(model.njnt) if model.jnt_bodyid[j] == body)
    origin = np.array(data.xpos[body]) + data.xmat[body].reshape(3, 3) @ model.jnt_pos[j]
    return float(max(hi[2] for lo, hi in _knob_boxes(model, data, body)) - origin[2])


def task_goal(lenv: le.LiberoEnv) -> list[list[str]]:
    """The bddl goal predicates of `lenv`'s task (what its expert is told; never a policy's input)."""
    return [list(p) for p in lenv.env.env.parsed_problem["goal_state"]]


def scene_now(lenv: le.LiberoEnv) -> Scene:
    """The `Scene` of `lenv`'s latest observation, whatever its state layout."""
    proprio = le.state_of(lenv)[:len(le.STATE_NAMES)]
    return scene_of(np.concatenate([proprio, le.scene_state(lenv)]))
