"""Scripted expert for libero-object: pick the named object, place it in the basket.

A waypoint controller over LIBERO's OSC_POSE delta actions (`libero_env.ACTION_NAMES`), driven by the poses of
the task's two objects of interest (LIBERO's `obj_of_interest`: the named object, then the basket) and the
end effector. Phases, each left when its waypoint is reached (or after a step budget):

  above    over the object, gripper open            descend  down to the grasp height
  close    hold, gripper closing (CLOSE_STEPS)      lift     straight up to the carry height
  carry    over the basket at the carry height      lower    down into the basket's mouth
  release  open the gripper and hold

The gripper keeps its reset orientation (a proportional correction on the axis-angle error), except for its yaw,
which turns to grasp the object across its narrower side. Works from the robosuite observation (`LiberoEnv.obs`),
so it needs the env, not only the policy's state: `act(lenv)`. `LiberoExpertPolicy` wraps it for the runner.
"""

from __future__ import annotations

import numpy as np

POS_SCALE = 0.05  # m per unit action (LIBERO's OSC output_max)
ROT_SCALE = 0.5  # rad per unit action
GAIN = 1.5  # position gain on the waypoint error (in units of POS_SCALE)
ABOVE = 0.10  # m above the object before descending
CARRY_Z = 0.20  # m, carry height (absolute; the basket rim is at ~0.05)
LOWER_Z = 0.14  # m, release height above the basket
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


class LiberoObjectExpert:
    """The pick-and-place waypoint expert of one episode; `begin(lenv)` after each reset, then `act(lenv)`."""

    def __init__(self) -> None:
        self.phase = "above"
        self.t_phase = 0
        self.target_quat: np.ndarray | None = None
        self.grasp: np.ndarray | None = None  # where the fingers closed
        self.last: np.ndarray | None = None  # the previous eef position

    def begin(self, lenv) -> None:
        self.phase, self.t_phase = "above", 0
        self.grasp = self.last = None
        obj, _ = lenv.objects
        eef_q = np.asarray(lenv.obs["robot0_eef_quat"], np.float64)
        self.target_quat = _quat_mul(_yaw_quat(self._grasp_yaw(lenv, obj, eef_q)), eef_q)

    @staticmethod
    def _grasp_yaw(lenv, obj: str, eef_q: np.ndarray) -> float:
        """Yaw turn (rad, in [-pi/2, pi/2)) that closes the fingers along the object's narrower horizontal
        extent (the minor axis of its collision geoms' corners, seen from above)."""
        pts = _footprint_points(lenv, obj)  # (n, 2)
        if len(pts) < 3:
            return 0.0
        evals, evecs = np.linalg.eigh(np.cov((pts - pts.mean(0)).T))
        if evals[1] < 1.2 * evals[0]:  # round from above (a can): keep the reset yaw
            return 0.0
        narrow = evecs[:, 0]
        finger = _rotate(eef_q, np.array([0.0, 1.0, 0.0]))  # the direction the fingers close along (eef y)
        yaw = np.arctan2(narrow[1], narrow[0]) - np.arctan2(finger[1], finger[0])
        return float((yaw + np.pi / 2) % np.pi - np.pi / 2)

    def _waypoint(self, lenv) -> tuple[np.ndarray, float]:
        from dit_policy.envs.libero_env import object_pose

        obj, basket = lenv.objects
        p_obj, _ = object_pose(lenv, obj)
        p_bas, _ = object_pose(lenv, basket)
        eef = np.asarray(lenv.obs["robot0_eef_pos"], np.float64)
        grasp_z = max(p_obj[2] + GRASP_DZ, MIN_GRASP_Z)
        ph = self.phase
        if ph == "above":
            return np.array([p_obj[0], p_obj[1], max(grasp_z + ABOVE, eef[2] if self.t_phase == 0 else 0)]), -1.0
        if ph == "descend":
            return np.array([p_obj[0], p_obj[1], grasp_z]), -1.0
        if ph == "close":
            return self.grasp if self.grasp is not None else eef, 1.0
        if ph == "lift":
            return np.array([eef[0], eef[1], CARRY_Z]), 1.0
        if ph == "carry":
            return np.array([p_bas[0], p_bas[1], CARRY_Z]), 1.0
        if ph == "lower":
            return np.array([p_bas[0], p_bas[1], LOWER_Z]), 1.0
        return eef, -1.0

    def act(self, lenv) -> np.ndarray:
        """The next 7-D action for the env's latest observation."""
        if self.target_quat is None:
            self.begin(lenv)
        eef = np.asarray(lenv.obs["robot0_eef_pos"], np.float64)
        for _ in range(len(PHASES)):
            target, grip = self._waypoint(lenv)
            err = target - eef
            done_wp = np.linalg.norm(err) < REACHED or self.phase == "lift" and eef[2] > CARRY_Z - 0.02
            if self.phase == "close":
                done_wp = self.t_phase >= CLOSE_STEPS
            if self.phase == "descend" and self.t_phase > 8 and self.last is not None:
                done_wp = done_wp or np.linalg.norm(eef - self.last) < 5e-4  # stalled on the object's top
            if (done_wp or self.t_phase >= BUDGET[self.phase]) and self.phase != "release":
                if self.phase == "descend":
                    self.grasp = target
                self.phase, self.t_phase = PHASES[PHASES.index(self.phase) + 1], 0
                continue
            break
        self.t_phase += 1
        self.last = eef
        if self.phase == "above" and np.linalg.norm(err[:2]) > 0.02:
            err[2] = max(err[2], 0.0)  # never go down before being over the object
        q = np.asarray(lenv.obs["robot0_eef_quat"], np.float64)
        rot = _axis_angle(_quat_mul(self.target_quat, _quat_conj(q)))
        action = np.concatenate([np.clip(GAIN * err / POS_SCALE, -1, 1), np.clip(rot / ROT_SCALE, -1, 1), [grip]])
        return action.astype(np.float32)


def _footprint_points(lenv, obj: str) -> np.ndarray:
    """World (x, y) of the bounding-box corners of an object's collision geoms (a robosuite object's bodies)."""
    import mujoco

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
        center, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        corners = center + signs * half  # (8, 3) in the geom frame
        world = data.geom_xpos[g] + corners @ data.geom_xmat[g].reshape(3, 3).T  # (8, 3)
        pts.append(world[:, :2])
    return np.concatenate(pts) if pts else np.zeros((0, 2))
