"""Scripted experts for LIBERO tasks of several skills (libero-goal, libero-10): a plan read from the task's bddl
goal, each step a skill that acts on the task-independent "scene" state.

`plan_of(goal)` turns the goal's predicates into steps, in an order that can be done:

  (open R)                 OpenDrawer: pinch the drawer's handle bar across its length, pull it out
  (close R) / (close F)    CloseDrawer: push the drawer (or a door's edge) shut with the closed hand
  (turnon F)               TurnOn: push the stove knob's pointer round
  (on|in O T)              Place: pick O (a bowl by its rim, anything else across its narrower side) and set it
                           on or into T (an object, or a region site); a closed drawer that T lies in is
                           opened first; a plate is pushed there instead (Push)

Opening steps come first, closing steps last. Every step acts on a `Scene` (the poses and joint positions of
a "scene" state, `scene_of`) and the task's `Geometry`: the fixed shapes and offsets (object corners, region
sites, drawer handles) measured once in a private env (`geometry_of`), each an `Anchor` carried by a scene body
(and its drawer's slide joint), so the same expert runs from an env (demo generation) or from states alone
(`dit-eval --policy expert`). `GoalExpert.act(scene)` gives the next 7-D action.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from dit_policy.envs import libero_env as le
from dit_policy.envs import libero_expert as lx

PUSH_SPEED = 0.6  # action units (x POS_SCALE m per step) while pushing or pulling
HANDLE_ABOVE = 0.08  # m above a handle before descending onto it
OPENED = -0.15  # wooden/white cabinet drawer qpos when pulled out (LIBERO's open range is qpos < -0.14)
CLOSE_TILT = np.deg2rad(35)  # the hand pushing a drawer shut leans this far from straight down, fingertips first
TILT = np.deg2rad(75)  # the hand pinches a drawer handle pointing this far from straight down, into the drawer
CLOSED = -0.002  # ... and shut (LIBERO's close range is qpos > -0.005 for these)
KNOB_TURNED = 0.7  # rad; LIBERO's stove is on at >= 0.5
RETREAT = 0.10  # m the hand rises after a step before the next begins
SURFACE_TOL = 0.02  # m a surface may lie above its region site and still be the one the site marks
RIM_REACH = 0.03  # m beyond a region's box where a container's walls still count as its rim
DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # x y z w: the hand pointing straight down, fingers along world y (reset)
FINE_GAIN = 3.0  # position gain for the last centimetres (LIBERO's OSC leaves ~1 cm of steady error at GAIN)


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
    handle_axes: dict[str, np.ndarray]  # slide joint -> the bar's long axis in its body's frame (3,)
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
    w, x, y, z = data.xquat[rid]
    quat = np.array([x, y, z, w])
    inv = lx._quat_conj(quat)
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
    handles, handle_axes = {}, {}
    for j in range(model.njnt):
        name = model.joint(j).name
        if name not in le.SCENE_JOINTS or model.jnt_type[j] != 2:
            continue
        h, axis = _handle(model, data, int(model.jnt_bodyid[j]))
        if h is not None:
            handles[name] = _anchor(lenv, int(model.jnt_bodyid[j]), h, roots)
            rid = next(k for k, v in roots.items() if v == handles[name].body)
            w, x, y, z = data.xquat[rid]
            handle_axes[name] = lx._rotate(lx._quat_conj(np.array([x, y, z, w])), axis)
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
    return Geometry(points, sites, handles, handle_axes, knobs, np.asarray(e.robots[0].base_pos, np.float64))


def _handle(model, data, drawer: int) -> tuple[np.ndarray | None, np.ndarray]:
    """(centre of the drawer's handle bar (3,), the bar's long axis in the world (3,)): the geom of the drawer
    body that sticks out furthest along its opening direction, among the small ones."""
    j = next(j for j in range(model.njnt) if model.jnt_bodyid[j] == drawer)
    pull = -(data.xmat[drawer].reshape(3, 3) @ model.jnt_axis[j])  # opening moves qpos negative
    boxes = _geom_boxes(model, data, {drawer})
    if not boxes:
        return None, np.zeros(3)
    centres = np.array([(lo + hi) / 2 for lo, hi in boxes])
    ext = np.array([hi - lo for lo, hi in boxes])
    small = [k for k in range(len(boxes)) if ext[k].max() < 0.12]
    if not small:
        return None, np.zeros(3)
    k = max(small, key=lambda k: float(centres[k] @ pull))
    # the bar spans its mounts: every small geom within 3 cm of the outermost along the pull direction
    near = [i for i in small if float((centres[k] - centres[i]) @ pull) < 0.03]
    lo = np.min([boxes[i][0] for i in near], 0)
    hi = np.max([boxes[i][1] for i in near], 0)
    span = hi - lo
    span[2] = 0.0
    span -= np.abs(pull) * span  # the long axis lies across the pull direction
    axis = span / max(np.linalg.norm(span), 1e-9)
    centre = centres[k].copy()
    return centre, axis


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


def _to(target: np.ndarray, scene: Scene, grip: float, rot_quat: np.ndarray | None, gain: float = lx.GAIN,
        cap: float = 1.0) -> np.ndarray:
    """The 7-D action moving the end effector towards `target`, turning it to `rot_quat` (None: keep)."""
    err = target - scene.eef_pos
    move = np.clip(gain * err / lx.POS_SCALE, -cap, cap)
    rot = (lx._axis_angle(lx._quat_mul(rot_quat, lx._quat_conj(scene.eef_quat))) if rot_quat is not None
           else np.zeros(3))
    return np.concatenate([move, np.clip(rot / lx.ROT_SCALE, -1, 1), [grip]]).astype(np.float32)


def _level(along: np.ndarray) -> np.ndarray:
    """The hand pointing straight down, fingers closing along world direction `along` (its horizontal part)."""
    yaw = np.arctan2(along[1], along[0]) - np.arctan2(-1.0, 0.0)  # DOWN's fingers lie along world -y
    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
    return lx._quat_mul(lx._yaw_quat(yaw), DOWN)


def _across(scene: Scene, along: np.ndarray) -> np.ndarray:
    """The end effector's orientation turned in yaw so its fingers close along world direction `along`."""
    finger = lx._rotate(scene.eef_quat, np.array([0.0, 1.0, 0.0]))
    yaw = np.arctan2(along[1], along[0]) - np.arctan2(finger[1], finger[0])
    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
    return lx._quat_mul(lx._yaw_quat(yaw), scene.eef_quat)


class Step:
    """One skill of a plan: `act(scene, geo)` until `done`."""

    done: bool = False
    name: str = "step"

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        raise NotImplementedError


class _Carry(lx.LiberoObjectExpert):
    """Pick an object across its narrower side and set it on or into a target, heights relative to the object
    and the target's surface (`View.target_top`), not to a fixed table (libero-object's `LiberoObjectExpert`)."""

    def _begin(self, v: lx.View) -> None:
        super()._begin(v)
        bottom, top = lx._bottom_z(v), lx.top_of(v.obj_pos, v.obj_quat, v.obj_points)
        self.grasp_z = bottom + max(min(0.5 * (top - bottom), GRASP_HEIGHT), 0.008)
        self.obj_top = top
        along = _narrowest(v, self.grasp_z)
        finger = lx._rotate(v.eef_quat, np.array([0.0, 1.0, 0.0]))
        turn = (np.arctan2(along[1], along[0]) - np.arctan2(finger[1], finger[0]) + np.pi / 2) % np.pi - np.pi / 2
        self.target_quat = lx._quat_mul(lx._yaw_quat(turn), v.eef_quat)  # the least yaw, the hand's own tilt kept
        self.slide = np.zeros(3)  # where along the object's long side the fingers close (`Place._slide`)
        # open the fingers only as wide as the object's narrow side needs (LIBERO's gripper action sets the
        # finger positions: -1 fully open, FINGER_OPEN apart; +1 shut), to keep clear of its neighbours
        finger = lx._rotate(self.target_quat, np.array([0.0, 1.0, 0.0]))
        pts = [lx._rotate(v.obj_quat, p) for p in v.obj_points]
        width = 2.0 * max((abs(float(p @ finger)) for p in pts), default=FINGER_OPEN)
        self.opening = min(width + GRASP_ROOM, FINGER_OPEN)
        self.open_grip = float(np.clip(1.0 - 2.0 * self.opening / FINGER_OPEN, -1.0, 1.0))

    def _ready(self, v: lx.View) -> bool:
        turn = lx._axis_angle(lx._quat_mul(self.target_quat, lx._quat_conj(v.eef_quat)))
        return float(np.linalg.norm(turn)) < READY_TURN

    def _waypoint(self, v: lx.View) -> tuple[np.ndarray, float]:
        eef, ph = v.eef_pos, self.phase
        if ph == "above":
            z = max(self.grasp_z + lx.ABOVE, self.obj_top + 0.05, eef[2] if self.t_phase == 0 else 0.0)
            g = v.obj_pos + self.slide
            return np.array([g[0], g[1], z]), self.open_grip
        if ph == "descend":
            g = v.obj_pos + self.slide
            return np.array([g[0], g[1], self.grasp_z]), self.open_grip
        if ph == "close":
            return self.grasp if self.grasp is not None else eef, 1.0
        over = v.target_top if self.clear_top is None else max(v.target_top, self.clear_top)
        carry_z = max(self.grasp_z + lx.LIFT, over + lx.PLACE_CLEAR + self.hang)
        if ph == "lift":
            return np.array([eef[0], eef[1], carry_z]), 1.0
        if ph == "carry":
            return np.array([v.basket_pos[0], v.basket_pos[1], carry_z]), 1.0
        if ph == "lower":
            return np.array([v.basket_pos[0], v.basket_pos[1], v.target_top + lx.PLACE_GAP + self.hang]), 1.0
        return eef + np.array([0.0, 0.0, 0.02]), -1.0


GRASP_HEIGHT = 0.05  # m above an object's bottom where tall objects are grasped
ROUND_TOL = 0.005  # m: grasp directions this near the narrowest count as narrowest (the least turn wins)
GRASP_BAND = 0.012  # m above and below the grasp height that the fingers' pads span
FINGER_OPEN = 0.08  # m between the Panda's fingers fully open
FINGER_THICK = 0.012  # m from a finger's inner face to its outer one
GRASP_ROOM = 0.03  # m the open fingers leave about an object's narrow side, in all
ELONGATED = 1.5  # an object slides its grasp only if its long side is this many times its narrow one
SLIDE_SHARE = 0.5  # the grasp point slides at most this share of the object's half length along its long side
SLIDE_ENOUGH = 0.02  # m of room around each open finger beyond which sliding gains nothing
READY_TURN = 0.1  # rad: the hand starts down onto an object only once turned this close to its grasp
RELEASED = 12  # steps of rising with the gripper open that end a Place step


def _footprint(name: str, scene: Scene, geo: Geometry) -> float:
    """Horizontal radius (m) of an object's collision boxes."""
    pts = geo.points.get(name)
    return float(np.linalg.norm(pts[:, :2], axis=1).max()) if pts is not None and len(pts) else 0.03


def _clear_spot(site: Site, scene: Scene, geo: Geometry, obj: str) -> np.ndarray:
    """Where in a region to set `obj` down: its centre, or where the object's footprint overlaps the other
    objects' least, among points of the region's inner half."""
    centre = site.centre.at(scene)
    if site.inside:
        return centre
    r = _footprint(obj, scene, geo)
    others = [(scene.poses[n][0][:2], _footprint(n, scene, geo)) for n in geo.points if n != obj and n in scene.poses]

    def clearance(p: np.ndarray) -> float:
        return min((float(np.linalg.norm(p[:2] - q)) - rq - r for q, rq in others), default=1.0)

    grid = [centre + np.array([dx * site.size[0], dy * site.size[1], 0.0])
            for dx in (-0.5, 0.0, 0.5) for dy in (-0.5, 0.0, 0.5)]
    if clearance(centre) >= 0.0:
        return centre
    return max(grid, key=lambda p: (clearance(p), -float(np.linalg.norm(p - centre))))


def _narrowest(v: lx.View, z: float) -> np.ndarray:
    """The horizontal direction (3,) across which the object is narrowest at height `z` (its collision boxes
    that reach within GRASP_BAND of it: a moka pot's body below its handle and spout), to close the fingers
    along; world x for a shapeless object."""
    if len(v.obj_points) < 8:
        return np.array([1.0, 0.0, 0.0])
    boxes = np.stack([lx._rotate(v.obj_quat, p) for p in v.obj_points]).reshape(-1, 8, 3) + v.obj_pos
    band = [b for b in boxes if b[:, 2].min() <= z + GRASP_BAND and b[:, 2].max() >= z - GRASP_BAND]
    pts = np.concatenate(band or list(boxes))[:, :2]  # (n, 2)
    dirs = [np.array([np.cos(a), np.sin(a), 0.0]) for a in np.linspace(0.0, np.pi, 24, endpoint=False)]
    widths = [float(np.ptp(pts @ d[:2])) for d in dirs]
    finger = lx._rotate(v.eef_quat, np.array([0.0, 1.0, 0.0]))
    near = [d for d, w in zip(dirs, widths) if w <= min(widths) + ROUND_TOL]  # a round one: the least turn
    return max(near, key=lambda d: abs(float(d @ finger)))


class Place(Step):
    """Pick `obj` and set it on or into `target` (an object or a region site of the Geometry)."""

    def __init__(self, obj: str, target: str) -> None:
        self.obj, self.target, self.name = obj, target, f"place {obj} -> {target}"
        rim = any(k in obj for k in ("bowl", "plate", "mug"))  # hollow ones are pinched by the rim
        self.expert: lx.LiberoObjectExpert = lx.PlaceOnExpert() if rim else _Carry()
        self.handled = "mug" in obj  # its widest corner is the handle's: the wall is at the median radius
        self.expert.track = True
        self.done = False

    def view(self, scene: Scene, geo: Geometry) -> lx.View:
        pos, quat = scene.poses[self.obj]
        if self.target in geo.sites:
            site = geo.sites[self.target]
            spot, top = _clear_spot(site, scene, geo, self.obj), float(site.surface.at(scene)[2])
            self.expert.clear_top = float(site.rim.at(scene)[2])
        else:
            spot, tq = scene.poses[self.target]
            top = lx.top_of(spot, tq, geo.points[self.target])
        return lx.View(scene.eef_pos, scene.eef_quat, pos, quat, spot, geo.points[self.obj], top)

    def _slide(self, view: lx.View, scene: Scene, geo: Geometry) -> np.ndarray:
        """The grasp point's offset (3,) along the object's long side that keeps the open fingers furthest
        from the other objects (a neighbour standing within a finger's reach of the object's middle)."""
        finger = lx._rotate(self.expert.target_quat, np.array([0.0, 1.0, 0.0]))
        finger[2] = 0.0
        finger /= max(np.linalg.norm(finger), 1e-9)
        along = np.cross([0.0, 0.0, 1.0], finger)
        pts = np.stack([lx._rotate(view.obj_quat, p) for p in view.obj_points]) if len(view.obj_points) else None
        half = float(np.abs(pts @ along).max()) if pts is not None else 0.0
        if pts is None or half < ELONGATED * float(np.abs(pts @ finger).max()):
            return np.zeros(3)  # a round (or square) object is grasped through its middle
        others = [(scene.poses[n], geo.points[n]) for n in geo.points if n != self.obj and n in scene.poses
                  and len(geo.points[n])]

        def room(off: float) -> float:
            reach = self.expert.opening / 2 + FINGER_THICK
            tips = [view.obj_pos + off * along + k * reach * finger for k in (-1.0, 1.0)]
            return min([SLIDE_ENOUGH, *(_rect_distance(t, pose, p) for t in tips for pose, p in others)])

        offs = np.linspace(-SLIDE_SHARE * half, SLIDE_SHARE * half, 9)
        best = max(offs, key=lambda o: (round(room(o), 3), -abs(o)))
        return best * along

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        view = self.view(scene, geo)
        if self.handled and self.expert.radius is None and len(view.obj_points):
            self.expert.radius = float(np.median(np.linalg.norm(view.obj_points[:, :2], axis=1)))
        if isinstance(self.expert, _Carry) and self.expert.target_quat is None:
            self.expert._begin(view)
            self.expert.slide = self._slide(view, scene, geo)
        action = self.expert.act(view)
        if self.expert.phase == "release" and self.expert.t_phase >= RELEASED:
            self.done = True
        return action


def plan_of(goal: list[list[str]], geo: Geometry) -> list[Step]:
    """The steps that reach a bddl goal (its predicates, e.g. [["on", "akita_black_bowl_1", "plate_1"]])."""
    first: list[Step] = []
    middle: list[Step] = []
    last: list[Step] = []
    for pred in goal:
        kind, args = pred[0].lower(), pred[1:]
        if kind in ("on", "in"):
            obj, target = args
            site = geo.sites.get(target)
            if site is not None and site.joint is not None and site.inside:
                first.append(OpenDrawer(site.joint))
            middle.append(Push(obj, target) if obj.startswith("plate") and target in geo.sites else Place(obj, target))
        elif kind == "open":
            first.append(OpenDrawer(geo.sites[args[0]].joint))
        elif kind == "close":
            last.append(CloseDrawer(_joint_of(args[0], geo)))
        elif kind == "turnon":
            middle.append(TurnOn(next(iter(geo.knobs))))
        else:
            raise ValueError(f"no scripted skill for the goal predicate {pred}")
    return first + middle + last


def _joint_of(name: str, geo: Geometry) -> str:
    if name in geo.sites and geo.sites[name].joint is not None:
        return geo.sites[name].joint
    joints = [j for j in geo.handles if j.startswith(name)]
    if not joints:
        raise ValueError(f"no drawer or door joint for '{name}'")
    return joints[0]


class GoalExpert:
    """Runs a plan's steps in turn (`act(scene)` each control step); after the last, holds still."""

    def __init__(self, steps: list[Step], geo: Geometry) -> None:
        self.steps, self.geo, self.k = steps, geo, 0

    @property
    def step(self) -> Step | None:
        return self.steps[self.k] if self.k < len(self.steps) else None

    def act(self, scene: Scene) -> np.ndarray:
        while self.step is not None and self.step.done:
            self.k += 1
        if self.step is None:
            return _to(scene.eef_pos, scene, -1.0, None)
        return self.step.act(scene, self.geo)


TWIST = 0.05  # rad of wrist yaw per step while turning a knob
KNOB_GRIP = 0.02  # m below the knob grip's top where the fingers close


class TurnOn(Step):
    """Turn a knob: fingers across its grip bar, close on it, twist the wrist about the knob's axis."""

    def __init__(self, joint: str) -> None:
        self.joint, self.name, self.phase, self.t, self.last = joint, f"turn on {joint}", "above", 0, None
        self.quat: np.ndarray | None = None

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        knob = geo.knobs[self.joint]
        q = scene.joints[self.joint]
        if self.t == 0 and q * knob.sign >= KNOB_TURNED:  # on already
            self.done = True
        grip_pt = knob.axis.at(scene) + np.array([0.0, 0.0, knob.top - KNOB_GRIP])
        if self.quat is None:
            carrier = scene.poses[knob.axis.body][1] if knob.axis.body else np.array([0.0, 0.0, 0.0, 1.0])
            bar = lx._rotate(lx._quat_mul(carrier, lx._yaw_quat(knob.sign * q)), knob.bar)
            self.quat = _across(scene, np.cross([0.0, 0.0, 1.0], bar))
        target, grip, quat = grip_pt, 1.0, self.quat
        err = float(np.linalg.norm(grip_pt - scene.eef_pos))
        stalled = self.last is not None and self.t > 10 and np.linalg.norm(scene.eef_pos - self.last) < 5e-4
        self.last = scene.eef_pos
        self.t += 1
        if self.phase == "above":
            target, grip = grip_pt + np.array([0.0, 0.0, HANDLE_ABOVE]), -1.0
            if np.linalg.norm(target - scene.eef_pos) < 0.012 or self.t > 80:
                self.phase, self.t = "descend", 0
        elif self.phase == "descend":
            grip = -1.0
            if err < 0.006 or stalled or self.t > 40:
                self.phase, self.t = "close", 0
        elif self.phase == "close":
            if self.t > lx.CLOSE_STEPS:
                self.phase, self.t = "twist", 0
        elif self.phase == "twist":
            quat = lx._quat_mul(lx._yaw_quat(knob.sign * TWIST), scene.eef_quat)
            if q * knob.sign >= KNOB_TURNED or self.t > 60:
                self.phase, self.t = "release", 0
        else:
            target, grip, quat = scene.eef_pos + np.array([0.0, 0.0, 0.02]), -1.0, None
            self.done = self.t >= RELEASED
        return _to(target, scene, grip, quat)



def _quat_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / max(np.linalg.norm(axis), 1e-9)
    return np.array([*(axis * np.sin(angle / 2)), np.cos(angle / 2)])


class OpenDrawer(Step):
    """Pull a drawer out by its handle bar: the hand tilted to point nearly level into the drawer (clear of the
    handle above and the table below), fingers straddling the bar top and bottom, closed, pulled until open."""

    def __init__(self, joint: str) -> None:
        self.joint, self.name, self.phase, self.t, self.last = joint, f"open {joint}", "front", 0, None
        self.quat: np.ndarray | None = None

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        handle = geo.handles[self.joint]
        bar, pull = handle.at(scene), -handle.direction(scene)
        pull = pull / max(np.linalg.norm(pull), 1e-9)
        if self.quat is None:
            level = _across(scene, pull)  # fingers along the pull direction, pointing down
            self.quat = lx._quat_mul(_quat_about(np.cross([0.0, 0.0, -1.0], -pull), TILT), level)
        approach = lx._rotate(self.quat, np.array([0.0, 0.0, 1.0]))
        stalled = self.last is not None and self.t > 10 and np.linalg.norm(scene.eef_pos - self.last) < 5e-4
        self.last = scene.eef_pos
        self.t += 1
        rot_err = float(np.linalg.norm(lx._axis_angle(lx._quat_mul(self.quat, lx._quat_conj(scene.eef_quat)))))
        q = scene.joints[self.joint]
        if self.t == 1 and q <= OPENED:  # open already (libero-10's drawers may start so)
            self.done = True
        if self.phase == "front":
            target = bar - approach * 0.08
            if (np.linalg.norm(target - scene.eef_pos) < 0.012 or stalled) and rot_err < 0.1 or self.t > 100:
                self.phase, self.t = "in", 0
            return _to(target, scene, -1.0, self.quat)
        if self.phase == "in":
            target = bar + approach * 0.005
            if np.linalg.norm(target - scene.eef_pos) < 0.006 or stalled or self.t > 50:
                self.phase, self.t = "close", 0
            return _to(target, scene, -1.0, self.quat)
        if self.phase == "close":
            if self.t >= lx.CLOSE_STEPS:
                self.phase, self.t = "pull", 0
            return _to(bar + approach * 0.005, scene, 1.0, self.quat)
        if self.phase == "pull":
            if q <= OPENED or self.t > 100:
                self.phase, self.t = "release", 0
            return _to(bar + pull * 0.04, scene, 1.0, self.quat, cap=PUSH_SPEED)
        # let go, back away from the handle, then rise
        self.done = self.t >= RELEASED + 8
        away = bar + pull * 0.08 + (np.array([0.0, 0.0, RETREAT]) if self.t > 8 else 0.0)
        return _to(away, scene, -1.0, self.quat if self.t <= 8 else None)


class CloseDrawer(Step):
    """Push a drawer shut by its handle: the closed hand, its fingers across the push (thin along it) and
    pitched to lead with the fingertips (the hand's back clear of the drawer above), pushed in until closed."""

    def __init__(self, joint: str) -> None:
        self.joint, self.name, self.phase, self.t = joint, f"close {joint}", "above", 0
        self.quat: np.ndarray | None = None

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        handle = geo.handles[self.joint]
        bar, pull = handle.at(scene), -handle.direction(scene)
        pull = pull / max(np.linalg.norm(pull), 1e-9)
        if self.quat is None:
            level = _level(np.cross([0.0, 0.0, 1.0], pull))
            self.quat = lx._quat_mul(_quat_about(np.cross([0.0, 0.0, -1.0], -pull), CLOSE_TILT), level)
        front = bar + pull * 0.05
        self.t += 1
        if self.t == 1 and scene.joints[self.joint] >= CLOSED:  # shut already
            self.done = True
        if self.phase == "above":
            target = front + np.array([0.0, 0.0, HANDLE_ABOVE])
            if np.linalg.norm(target - scene.eef_pos) < 0.012 or self.t > 80:
                self.phase, self.t = "lower", 0
            return _to(target, scene, 1.0, self.quat)
        if self.phase == "lower":
            if np.linalg.norm(front - scene.eef_pos) < 0.01 or self.t > 40:
                self.phase, self.t = "push", 0
            return _to(front, scene, 1.0, self.quat)
        if self.phase == "push":
            if scene.joints[self.joint] >= CLOSED or self.t > 100:
                self.phase, self.t = "release", 0
            return _to(bar - pull * 0.03, scene, 1.0, self.quat, cap=PUSH_SPEED)
        self.done = self.t >= RELEASED
        return _to(scene.eef_pos + pull * 0.02 + np.array([0.0, 0.0, 0.02]), scene, -1.0, None)


PUSH_Z = 0.012  # m above the pushed dish's bottom where the closed fingertips push its rim from inside
PUSH_DONE = 0.01  # m from a waypoint that ends its leg of a push
PUSH_INSIDE = 0.035  # m from the dish's centre, towards the waypoint, where the fingertips go down (its rim's
# inner slope begins ~0.042 out on a LIBERO plate): the rim is pushed where its normal points along the push
PUSH_MARGIN = 0.01  # m the pushed object keeps from every other object along its route
PUSH_REACH = 0.78  # m from the robot's base (horizontally) that a pushed object's centre may go
PUSH_GRID = 0.02  # m between the pushed centre's grid points in `push_route`


def _rect_distance(p: np.ndarray, pose: tuple[np.ndarray, np.ndarray], points: np.ndarray) -> float:
    """Horizontal distance (m) from point `p` to an object's footprint (its boxes' extent in its own frame)."""
    pos, quat = pose
    local = lx._rotate(lx._quat_conj(quat), np.array([p[0] - pos[0], p[1] - pos[1], 0.0]))[:2]
    lo, hi = points[:, :2].min(0), points[:, :2].max(0)
    d = np.maximum(np.maximum(lo - local, local - hi), 0.0)
    return float(np.linalg.norm(d))


def push_route(obj: str, site: Site, scene: Scene, geo: Geometry) -> list[np.ndarray]:
    """Waypoints (xy, (2,)) for the centre of a pushed disc-like `obj` into `site`: the shortest path over a
    PUSH_GRID grid of centre positions within PUSH_REACH of the robot's base that keeps PUSH_MARGIN from every
    other object's footprint (an object already nearer than that may not be approached further), to the
    region point nearest its centre that is clear; the path's corners are the waypoints."""
    import heapq

    start = scene.poses[obj][0][:2]
    r = _footprint(obj, scene, geo)
    others = [(scene.poses[n], geo.points[n]) for n in geo.points if n != obj and n in scene.poses
              and len(geo.points[n])]
    floor = [min(PUSH_MARGIN, _rect_distance(start, pose, pts) - r - 0.002) for pose, pts in others]

    def ok(p: np.ndarray) -> bool:
        return all(_rect_distance(p, pose, pts) - r >= f for (pose, pts), f in zip(others, floor)) and \
            float(np.linalg.norm(p - geo.base[:2])) <= PUSH_REACH

    centre = site.centre.at(scene)[:2]
    goals = [centre + np.array([dx * site.size[0], dy * site.size[1]])
             for dx in np.linspace(-0.8, 0.8, 9) for dy in np.linspace(-0.8, 0.8, 9)]
    goals = sorted((g for g in goals if ok(g)), key=lambda g: float(np.linalg.norm(g - centre)))
    if not goals:
        return [centre]
    goal = goals[0]
    cell = PUSH_GRID
    node = lambda p: (int(round((p[0] - start[0]) / cell)), int(round((p[1] - start[1]) / cell)))  # noqa: E731
    at = lambda n: start + np.array(n, np.float64) * cell  # noqa: E731
    end = node(goal)
    dist, prev, heap = {(0, 0): 0.0}, {}, [(0.0, (0, 0))]
    while heap:
        d, n = heapq.heappop(heap)
        if n == end:
            break
        if d > dist.get(n, np.inf):
            continue
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                m = (n[0] + dx, n[1] + dy)
                if m == n or abs(m[0]) > 40 or abs(m[1]) > 40 or not (m == end or ok(at(m))):
                    continue
                nd = d + cell * float(np.hypot(dx, dy))
                if nd < dist.get(m, np.inf):
                    dist[m], prev[m] = nd, n
                    heapq.heappush(heap, (nd, m))
    if end not in prev:
        return [goal]
    path = [end]
    while path[-1] != (0, 0):
        path.append(prev[path[-1]])
    path = path[::-1]
    corners = [at(path[k]) for k in range(1, len(path) - 1)
               if (path[k][0] - path[k - 1][0], path[k][1] - path[k - 1][1])
               != (path[k + 1][0] - path[k][0], path[k + 1][1] - path[k][1])]
    return [*_shortcut(start, corners, ok), goal]


def _shortcut(start: np.ndarray, corners: list[np.ndarray], ok) -> list[np.ndarray]:
    """Drop the corners a straight push can skip (the segment from the last kept point stays clear)."""
    out, last = [], start
    for k, c in enumerate(corners):
        nxt = corners[k + 1] if k + 1 < len(corners) else None
        if nxt is not None and all(ok(last + (nxt - last) * f) for f in np.linspace(0.0, 1.0, 16)):
            continue
        out.append(c)
        last = c
    return out


class Push(Step):
    """Push a dish (a plate) over the table into a region, along `push_route`: the closed fingertips lowered
    into the dish just inside its rim on the side of the next waypoint, then moved towards it, so they drive
    the rim from inside where its normal points along the push (pushing down on its slope, never lifting it;
    a dish that drifts aside turns the push with it) and the hand stays over the dish, clear of whatever
    stands around it."""

    def __init__(self, obj: str, target: str) -> None:
        self.obj, self.target, self.name = obj, target, f"push {obj} -> {target}"
        self.phase, self.t, self.route = "above", 0, None

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        pos, quat = scene.poses[self.obj]
        pts = geo.points[self.obj]
        if self.route is None:
            self.route = push_route(self.obj, geo.sites[self.target], scene, geo)
        bottom = pos[2] + min(lx._rotate(quat, p)[2] for p in pts)
        gap = self.route[0] - pos[:2]
        dist = float(np.linalg.norm(gap))
        if dist < PUSH_DONE and len(self.route) > 1:  # the next leg: lift out, go in again behind the rim
            self.route.pop(0)
            self.phase, self.t = "above", 0
            gap = self.route[0] - pos[:2]
            dist = float(np.linalg.norm(gap))
        u = np.array([*(gap / max(dist, 1e-9)), 0.0])
        inside = np.array([*(pos[:2] + u[:2] * PUSH_INSIDE), bottom + PUSH_Z])
        level = _level(np.cross([0.0, 0.0, 1.0], u))
        self.t += 1
        if self.phase == "above":
            target = inside + np.array([0.0, 0.0, 0.06])
            if np.linalg.norm(target - scene.eef_pos) < 0.008 or self.t > 80:
                self.phase, self.t = "lower", 0
            return _to(target, scene, 1.0, level, gain=FINE_GAIN)
        if self.phase == "lower":
            if abs(inside[2] - scene.eef_pos[2]) < 0.005 or self.t > 40:
                self.phase, self.t = "push", 0
            return _to(inside, scene, 1.0, level, gain=FINE_GAIN)
        if self.phase == "push":
            if dist < PUSH_DONE or self.t > 200:
                self.phase, self.t = "release", 0
            ahead = inside + u * min(dist + 0.01, 0.03)
            return _to(ahead, scene, 1.0, level, cap=PUSH_SPEED)
        self.done = self.t >= RELEASED
        return _to(scene.eef_pos + np.array([0.0, 0.0, 0.03]), scene, 1.0, level)


GOAL_SUITES: tuple[str, ...] = ("libero-goal", "libero-10")  # the suites whose expert is a GoalExpert


def task_goal(lenv: le.LiberoEnv) -> list[list[str]]:
    """The bddl goal predicates of `lenv`'s task (what its expert is told; never a policy's input)."""
    return [list(p) for p in lenv.env.env.parsed_problem["goal_state"]]


def scene_now(lenv: le.LiberoEnv) -> Scene:
    """The `Scene` of `lenv`'s latest observation, whatever its state layout."""
    proprio = le.state_of(lenv)[:len(le.STATE_NAMES)]
    return scene_of(np.concatenate([proprio, le.scene_state(lenv)]))


def expert_of(lenv: le.LiberoEnv) -> GoalExpert:
    """A fresh GoalExpert for `lenv`'s task (after a reset: the geometry is measured in the current state)."""
    goal = task_goal(lenv)
    geo = geometry_of(lenv, goal)
    return GoalExpert(plan_of(goal, geo), geo)
