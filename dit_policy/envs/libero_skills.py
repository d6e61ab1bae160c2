"""The skills a LIBERO goal plan is made of (`libero_goal_expert.plan_of`), each a `Step` acting on a `Scene` and
the task's `Geometry` (`libero_geometry`) until `done`:

  TurnOn       fingers across a knob's grip bar, closed on it, the wrist twisted about the knob's axis
  OpenDrawer   the hand tilted to point nearly level into the drawer, pinching its handle bar top and bottom,
               pulled until open (clear of the handle above and of the table below)
  CloseDrawer  the closed hand, pitched to lead with its fingertips, pushing the handle in until shut
  Push         a dish (a plate) pushed from inside its rim along `push_route`, round the objects in the way

and the motion helpers they share (`_to`: a delta action towards a target pose). A skill whose goal holds
already when it starts is done at once.
"""

from __future__ import annotations

import numpy as np

from dit_policy.envs import libero_expert as lx
from dit_policy.envs.libero_geometry import Geometry, Scene, Site

PUSH_SPEED = 0.6  # action units (x POS_SCALE m per step) while pushing or pulling
HANDLE_ABOVE = 0.08  # m above a handle before descending onto it
OPENED = -0.15  # wooden/white cabinet drawer qpos when pulled out (LIBERO's open range is qpos < -0.14)
CLOSE_TILT = np.deg2rad(35)  # the hand pushing a drawer shut leans this far from straight down, fingertips first
TILT = np.deg2rad(75)  # the hand pinches a drawer handle pointing this far from straight down, into the drawer
CLOSED = -0.002  # ... and shut (LIBERO's close range is qpos > -0.005 for these)
KNOB_TURNED = 0.7  # rad; LIBERO's stove is on at >= 0.5
RETREAT = 0.10  # m the hand rises after a step before the next begins
DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # x y z w: the hand pointing straight down, fingers along world y (reset)
FINE_GAIN = 3.0  # position gain for the last centimetres (LIBERO's OSC leaves ~1 cm of steady error at GAIN)
RELEASED = 12  # steps of rising with the gripper open that end a step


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


def _footprint(name: str, scene: Scene, geo: Geometry) -> float:
    """Horizontal radius (m) of an object's collision boxes."""
    pts = geo.points.get(name)
    return float(np.linalg.norm(pts[:, :2], axis=1).max()) if pts is not None and len(pts) else 0.03


class Step:
    """One skill of a plan: `act(scene, geo)` until `done`."""

    done: bool = False
    name: str = "step"

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        raise NotImplementedError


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


def _handle_pose(geo: Geometry, joint: str, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(the drawer's handle bar centre (3,), the unit direction (3,) that pulls it open) in `scene`."""
    handle = geo.handles[joint]
    pull = -handle.direction(scene)
    return handle.at(scene), pull / max(np.linalg.norm(pull), 1e-9)


def _tilted(level: np.ndarray, pull: np.ndarray, angle: float) -> np.ndarray:
    """Hand orientation `level` (pointing down) leaned `angle` from down towards the drawer (against `pull`)."""
    return lx._quat_mul(_quat_about(np.cross([0.0, 0.0, -1.0], -pull), angle), level)


class OpenDrawer(Step):
    """Pull a drawer out by its handle bar: the hand tilted to point nearly level into the drawer (clear of the
    handle above and the table below), fingers straddling the bar top and bottom, closed, pulled until open."""

    def __init__(self, joint: str) -> None:
        self.joint, self.name, self.phase, self.t, self.last = joint, f"open {joint}", "front", 0, None
        self.quat: np.ndarray | None = None

    def act(self, scene: Scene, geo: Geometry) -> np.ndarray:
        bar, pull = _handle_pose(geo, self.joint, scene)
        if self.quat is None:  # fingers along the pull direction, leaned into the drawer
            self.quat = _tilted(_across(scene, pull), pull, TILT)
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
        bar, pull = _handle_pose(geo, self.joint, scene)
        if self.quat is None:  # fingers across the push, leaned to lead with the fingertips
            self.quat = _tilted(_level(np.cross([0.0, 0.0, 1.0], pull)), pull, CLOSE_TILT)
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
    region point nearest its centre that is clear (if none is, the one that overlaps the others least, which
    may then be approached that far); the path's corners are the waypoints."""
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
    clear = sorted((g for g in goals if ok(g)), key=lambda g: float(np.linalg.norm(g - centre)))
    if clear:
        goal = clear[0]
    else:  # no point of the region is clear (an object beside it): the least overlap, approached that far
        def room(g: np.ndarray) -> float:
            return min((_rect_distance(g, pose, pts) - r for pose, pts in others), default=1.0)

        goal = max(goals, key=room)
        floor = [min(f, _rect_distance(goal, pose, pts) - r - 0.002) for (pose, pts), f in zip(others, floor)]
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
