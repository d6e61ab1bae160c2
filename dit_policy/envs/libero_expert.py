"""Scripted experts for LIBERO: libero-object (pick the named object, place it in the basket) and libero-spatial
(pick the black bowl the instruction locates, set it on the plate; `PlaceOnExpert`); `EXPERTS` maps suites.

A waypoint controller over LIBERO's OSC_POSE delta actions (`libero_env.ACTION_NAMES`), driven by the poses of
the task's two objects of interest (LIBERO's `obj_of_interest`: the named object, then the basket) and the
end effector. Phases, each left when its waypoint is reached (or after a step budget):

  above    over the object, gripper open            descend  down to the grasp height
  close    hold, gripper closing (CLOSE_STEPS)      lift     straight up to the carry height
  carry    over the basket at the carry height      lower    down into the basket's mouth
  release  open the gripper and hold

The gripper keeps its reset orientation (a proportional correction on the axis-angle error), except for its yaw,
which turns to grasp the object across its narrower side. It acts on a `View` (end effector, object and basket poses, the object's
shape as corner points in its own frame): `view_of_env` reads one from an env's observation (demo generation),
`view_of_state` from a task-independent "scene" state and the task's object names (`dit-eval --policy expert`,
`LiberoExpertPolicy` in `dit_policy.eval.suites.libero_object`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

POS_SCALE = 0.05  # m per unit action (LIBERO's OSC output_max)
ROT_SCALE = 0.5  # rad per unit action
GAIN = 1.5  # position gain on the waypoint error (in units of POS_SCALE)
ABOVE = 0.10  # m above the object before descending
CARRY_Z = 0.22  # m, the lowest carry height
LOWER_Z = 0.14  # m, the lowest release height
CARRY_CLEAR = 0.17  # m, the held object's bottom stays this high while carried (over the basket's handle)
RELEASE_CLEAR = 0.10  # m, the held object's bottom when it is let go over the basket
GRASP_DZ = 0.0  # grasp point relative to the object's body origin
MIN_GRASP_Z = 0.005
CLOSE_STEPS = 20
REACHED = 0.01  # m
PHASES = ("above", "descend", "close", "lift", "carry", "lower", "release")
BUDGET = {"above": 80, "descend": 50, "close": CLOSE_STEPS, "lift": 40, "carry": 80, "lower": 30, "release": 1000}


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([-q[0], -q[1], -q[2], q[3]])


def _axis_angle(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    s = np.linalg.norm(q[:3])
    if s < 1e-9:
        return np.zeros(3)
    return q[:3] / s * 2.0 * np.arctan2(s, q[3])


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _quat_mul(_quat_mul(q, np.array([*v, 0.0])), _quat_conj(q))[:3]


class View(NamedTuple):
    """What the expert sees: poses (quaternions x y z w) and the object's shape in its body frame."""

    eef_pos: np.ndarray  # (3,)
    eef_quat: np.ndarray  # (4,)
    obj_pos: np.ndarray  # (3,)
    obj_quat: np.ndarray  # (4,)
    basket_pos: np.ndarray  # (3,) the receptacle (basket, plate, ...)
    obj_points: np.ndarray  # (n, 3) corners of the object's collision boxes, object frame
    target_top: float = 0.0  # world height of the receptacle's highest point (PlaceOnExpert)


def _quat_of_axis_angle(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-9:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.array([*(np.asarray(v) / angle * np.sin(angle / 2)), np.cos(angle / 2)])


def object_points(lenv, obj: str) -> np.ndarray:
    """Corners (n, 3) of the collision-geom bounding boxes of `obj` (a robosuite object's bodies), in the
    object's body frame (fixed per object, so computed once per task)."""
    import mujoco

    from dit_policy.envs.libero_env import object_pose

    model, data = lenv.env.sim.model._model, lenv.env.sim.data._data
    root = lenv.env.env.objects_dict[obj].root_body
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)  # (8, 3)
    pts = []
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        while b not in (bid, 0):
            b = model.body_parentid[b]
        if b != bid or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
            continue
        corners = model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]  # (8, 3), geom frame
        pts.append(data.geom_xpos[g] + corners @ data.geom_xmat[g].reshape(3, 3).T)  # (8, 3), world
    if not pts:
        return np.zeros((0, 3))
    pos, quat = object_pose(lenv, obj)
    world = np.concatenate(pts) - pos  # (n, 3)
    inv = _quat_conj(quat)
    return np.stack([_rotate(inv, p) for p in world])


def top_of(pos: np.ndarray, quat: np.ndarray, points: np.ndarray) -> float:
    """World height of the highest corner of a shape (`object_points`) at pose (pos, quat)."""
    return float(pos[2] + max(_rotate(quat, p)[2] for p in points)) if len(points) else float(pos[2])


def view_of_env(lenv, obj_points: np.ndarray, target_points: np.ndarray | None = None) -> View:
    """The expert's view of a LIBERO env's latest observation (`target_points`: the receptacle's shape)."""
    from dit_policy.envs.libero_env import object_pose

    obj, basket = lenv.objects_of_interest
    o = lenv.obs
    p, q = object_pose(lenv, obj)
    bp, bq = object_pose(lenv, basket)
    top = top_of(bp, bq, target_points) if target_points is not None else 0.0
    return View(np.asarray(o["robot0_eef_pos"], np.float64), np.asarray(o["robot0_eef_quat"], np.float64),
                p, q, bp, obj_points, top)


def view_of_state(state: np.ndarray, obj_points: np.ndarray, obj: str, basket: str,
                  target_points: np.ndarray | None = None) -> View:
    """The expert's view of a "scene" state (`libero_env.embodiment("scene")`) for a task on object `obj` and
    receptacle `basket` (LIBERO instance names: the expert knows its task, the state does not say it)."""
    from dit_policy.envs.libero_env import scene_pose

    s = np.asarray(state, np.float64)
    p, q = scene_pose(s, obj)
    bp, bq = scene_pose(s, basket)
    top = top_of(bp, bq, target_points) if target_points is not None else 0.0
    return View(s[0:3], _quat_of_axis_angle(s[3:6]), p, q, bp, obj_points, top)


class LiberoObjectExpert:
    """The pick-and-place waypoint expert of one episode: `act(view)` each step (the first call starts it)."""

    def __init__(self) -> None:
        self.phase = "above"
        self.t_phase = 0
        self.target_quat: np.ndarray | None = None
        self.grasp: np.ndarray | None = None  # where the fingers closed
        self.last: np.ndarray | None = None  # the previous eef position
        self.hang = 0.0  # m, how far the held object reaches below the end effector
        self.clear_top: float | None = None  # m, a container's walls to carry over (None: the receptacle's top)

    def _begin(self, v: View) -> None:
        self.phase, self.t_phase = "above", 0
        self.grasp = self.last = None
        self.target_quat = _quat_mul(_yaw_quat(grasp_yaw(v)), v.eef_quat)

    def _waypoint(self, v: View) -> tuple[np.ndarray, float]:
        eef = v.eef_pos
        grasp_z = max(v.obj_pos[2] + GRASP_DZ, MIN_GRASP_Z)
        ph = self.phase
        if ph == "above":
            z = max(grasp_z + ABOVE, eef[2] if self.t_phase == 0 else 0.0)
            return np.array([v.obj_pos[0], v.obj_pos[1], z]), -1.0
        if ph == "descend":
            return np.array([v.obj_pos[0], v.obj_pos[1], grasp_z]), -1.0
        if ph == "close":
            return self.grasp if self.grasp is not None else eef, 1.0
        carry_z = max(CARRY_Z, CARRY_CLEAR + self.hang)
        if ph == "lift":
            return np.array([eef[0], eef[1], carry_z]), 1.0
        if ph == "carry":
            return np.array([v.basket_pos[0], v.basket_pos[1], carry_z]), 1.0
        if ph == "lower":
            return np.array([v.basket_pos[0], v.basket_pos[1], max(LOWER_Z, RELEASE_CLEAR + self.hang)]), 1.0
        return eef, -1.0

    def _ready(self, v: View) -> bool:
        """Whether the hand may start down onto the object once over it (subclasses may wait for its turn)."""
        return True

    def act(self, v: View) -> np.ndarray:
        """The next 7-D action (float32, in [-1, 1])."""
        if self.target_quat is None:
            self._begin(v)
        eef = v.eef_pos
        for _ in range(len(PHASES)):
            target, grip = self._waypoint(v)
            err = target - eef
            done_wp = np.linalg.norm(err) < REACHED or self.phase == "lift" and eef[2] > target[2] - 0.02
            if self.phase == "above":
                done_wp = done_wp and self._ready(v)
            if self.phase == "close":
                done_wp = self.t_phase >= CLOSE_STEPS
            if self.phase == "descend" and self.t_phase > 8 and self.last is not None:
                done_wp = done_wp or np.linalg.norm(eef - self.last) < 5e-4  # stalled on the object's top
            if (done_wp or self.t_phase >= BUDGET[self.phase]) and self.phase != "release":
                if self.phase == "descend":
                    self.grasp = np.array([target[0], target[1], eef[2]])
                    self.hang = float(eef[2] - _bottom_z(v))
                self.phase, self.t_phase = PHASES[PHASES.index(self.phase) + 1], 0
                continue
            break
        self.t_phase += 1
        self.last = eef
        if self.phase == "above" and np.linalg.norm(err[:2]) > 0.02:
            err[2] = max(err[2], 0.0)  # never go down before being over the object
        rot = _axis_angle(_quat_mul(self.target_quat, _quat_conj(v.eef_quat)))
        action = np.concatenate([np.clip(GAIN * err / POS_SCALE, -1, 1), np.clip(rot / ROT_SCALE, -1, 1), [grip]])
        return action.astype(np.float32)


RIM_DEPTH = 0.025  # m below a bowl's rim where the fingers pinch its wall
RIM_INSET = 0.006  # m from the bowl's outer radius to the middle of its wall
PLACE_GAP = 0.015  # m between the held object's bottom and the receptacle's top when let go
PLACE_CLEAR = 0.08  # m the held object's bottom clears the receptacle while carried
LIFT = 0.12  # m the hand rises above where it grasped (out of a drawer) before carrying


class PlaceOnExpert(LiberoObjectExpert):
    """Pick a bowl by its rim and set it on a receptacle (libero-spatial: the black bowl on the plate).

    The fingers straddle the bowl's wall on the side nearest the gripper (the hand turns so its fingers close
    along world x, towards the robot and the open side of a drawer), so the hollow bowl is pinched, not squeezed
    across. The bowl's centre
    keeps its offset from the hand, so carrying puts the hand over the receptacle plus that offset; heights are
    relative to the bowl and the receptacle (`View.target_top`), not to a fixed table.
    """

    radius: float | None = None  # m, the wall's outer radius (None: the object's widest corner)
    track: bool = False  # re-measure the object's offset from the hand while lifting it (it slips on grasping)

    def _begin(self, v: View) -> None:
        self.phase, self.t_phase = "above", 0
        self.grasp = self.last = None
        # fingers closing along world x: the rim point faces the robot, the open side of a drawer
        finger0 = _rotate(v.eef_quat, np.array([0.0, 1.0, 0.0]))
        turn = ((-np.arctan2(finger0[1], finger0[0])) + np.pi / 2) % np.pi - np.pi / 2
        self.target_quat = _quat_mul(_yaw_quat(turn), v.eef_quat)
        finger = _rotate(self.target_quat, np.array([0.0, 1.0, 0.0]))
        finger[2] = 0.0
        finger /= max(np.linalg.norm(finger), 1e-9)
        radius = self.radius or (float(np.abs(v.obj_points[:, :2]).max()) if len(v.obj_points) else 0.05)
        side = 1.0 if float(np.dot(v.eef_pos[:2] - v.obj_pos[:2], finger[:2])) >= 0 else -1.0
        self.offset = side * (radius - RIM_INSET) * finger  # (3,) grasp point minus bowl centre
        top = max(_rotate(v.obj_quat, p)[2] for p in v.obj_points) if len(v.obj_points) else 0.05
        self.rim_z = float(v.obj_pos[2] + top)

    def _waypoint(self, v: View) -> tuple[np.ndarray, float]:
        eef = v.eef_pos
        ph = self.phase
        g = v.obj_pos + self.offset
        if ph == "above":
            z = max(self.rim_z + ABOVE, eef[2] if self.t_phase == 0 else 0.0)
            return np.array([g[0], g[1], z]), -1.0
        if ph == "descend":
            return np.array([g[0], g[1], self.rim_z - RIM_DEPTH]), -1.0
        if ph == "close":
            return self.grasp if self.grasp is not None else eef, 1.0
        over = v.target_top if self.clear_top is None else max(v.target_top, self.clear_top)
        carry_z = max(self.rim_z - RIM_DEPTH + LIFT, over + PLACE_CLEAR + self.hang)
        if ph == "lift" and self.track:  # where the object really sits in the hand, once held
            self.offset = np.array([*(eef[:2] - v.obj_pos[:2]), 0.0])
        spot = v.basket_pos + self.offset
        if ph == "lift":
            return np.array([eef[0], eef[1], carry_z]), 1.0
        if ph == "carry":
            return np.array([spot[0], spot[1], carry_z]), 1.0
        if ph == "lower":
            return np.array([spot[0], spot[1], v.target_top + PLACE_GAP + self.hang]), 1.0
        return eef + np.array([0.0, 0.0, 0.02]), -1.0


def _bottom_z(v: View) -> float:
    """World height of the object's lowest corner (its body origin when its shape is unknown)."""
    if not len(v.obj_points):
        return float(v.obj_pos[2])
    return float(v.obj_pos[2] + min(_rotate(v.obj_quat, p)[2] for p in v.obj_points))


def grasp_yaw(v: View) -> float:
    """Yaw turn (rad, in [-pi/2, pi/2)) that closes the fingers along the object's narrower horizontal extent
    (the minor axis of its corners seen from above); 0 for objects round from above (cans)."""
    if len(v.obj_points) < 3:
        return 0.0
    pts = np.stack([_rotate(v.obj_quat, p) for p in v.obj_points])[:, :2]  # (n, 2), world-aligned
    evals, evecs = np.linalg.eigh(np.cov((pts - pts.mean(0)).T))
    if evals[1] < 1.2 * evals[0]:
        return 0.0
    narrow = evecs[:, 0]
    finger = _rotate(v.eef_quat, np.array([0.0, 1.0, 0.0]))  # the direction the fingers close along (eef y)
    yaw = np.arctan2(narrow[1], narrow[0]) - np.arctan2(finger[1], finger[0])
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


# suite -> the expert class of its tasks (every task of a suite shares one skill)
EXPERTS: dict[str, type[LiberoObjectExpert]] = {"libero-object": LiberoObjectExpert, "libero-spatial": PlaceOnExpert}
