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

import numpy as np

from dit_policy.envs import libero_env as le
from dit_policy.envs import libero_expert as lx
from dit_policy.envs.libero_geometry import Geometry, Scene, Site, geometry_of, scene_now, scene_of, task_goal
from dit_policy.envs.libero_skills import (
    RELEASED,
    CloseDrawer,
    OpenDrawer,
    Push,
    Step,
    TurnOn,
    _footprint,
    _rect_distance,
    _to,
)

__all__ = ["GOAL_SUITES", "GoalExpert", "Place", "check_scripted", "expert_of", "geometry_of", "plan_of",
           "scene_now", "scene_of", "task_goal"]

GOAL_SUITES: tuple[str, ...] = ("libero-goal", "libero-10")  # the suites whose expert is a GoalExpert
# tasks whose goal needs a skill the expert lacks: the microwave's hinged door (closing it, and setting a mug
# inside through its front); `check_scripted` refuses them in one line
UNSCRIPTED: dict[str, tuple[str, ...]] = {
    "libero-10": ("KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",)}


def check_scripted(suite: str, tasks) -> None:
    """ValueError naming the first of `tasks` of `suite` that has no scripted expert (`UNSCRIPTED`)."""
    for task in tasks:
        if task in UNSCRIPTED.get(suite, ()):
            raise ValueError(f"task '{task}' of {suite} has no scripted expert (no skill yet for the microwave's "
                             f"door): leave it out (--tasks / data.generate.tasks)")


class _Carry(lx.LiberoObjectExpert):
    """Pick an object across its narrower side and set it on or into a target, heights relative to the object
    and the target's surface (`View.target_top`), not to a fixed table (libero-object's `LiberoObjectExpert`)."""

    def _begin(self, v: lx.View) -> None:
        super()._begin(v)
        bottom, top = lx._bottom_z(v), lx.top_of(v.obj_pos, v.obj_quat, v.obj_points)
        self.grasp_z = bottom + max(min(0.5 * (top - bottom), GRASP_HEIGHT), 0.008)
        self.obj_top = top
        along, width = _narrowest(v, self.grasp_z)
        high = top - FINGER_LENGTH  # a tall object narrower up there (a bottle's neck): held there, the palm
        if high > self.grasp_z + 0.02 and _narrowest(v, high)[1] < width:  # clear of its top
            self.grasp_z = high
            along = _narrowest(v, high)[0]
        finger = lx._rotate(v.eef_quat, np.array([0.0, 1.0, 0.0]))
        turn = (np.arctan2(along[1], along[0]) - np.arctan2(finger[1], finger[0]) + np.pi / 2) % np.pi - np.pi / 2
        self.target_quat = lx._quat_mul(lx._yaw_quat(turn), v.eef_quat)  # the least yaw, the hand's own tilt kept
        self.slide = np.zeros(3)  # where along the object's long side the fingers close (`Place._slide`)
        self.gap = lx.PLACE_GAP  # m above the target's surface where the object is let go (`Place` sets it)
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
            return np.array([v.basket_pos[0], v.basket_pos[1], v.target_top + self.gap + self.hang]), 1.0
        return eef + np.array([0.0, 0.0, 0.02]), -1.0


GRASP_HEIGHT = 0.05  # m above an object's bottom where tall objects are grasped
ROUND_TOL = 0.005  # m: grasp directions this near the narrowest count as narrowest (the least turn wins)
GRASP_BAND = 0.012  # m above and below the grasp height that the fingers' pads span
FINGER_OPEN = 0.08  # m between the Panda's fingers fully open
FINGER_LENGTH = 0.04  # m the fingertips reach below the palm (a grasp lower on a tall object puts the palm on it)
FINGER_THICK = 0.012  # m from a finger's inner face to its outer one
GRASP_ROOM = 0.03  # m the open fingers leave about an object's narrow side, in all
ELONGATED = 1.5  # an object slides its grasp only if its long side is this many times its narrow one
SLIDE_SHARE = 0.5  # the grasp point slides at most this share of the object's half length along its long side
SLIDE_ENOUGH = 0.02  # m of room around each open finger beyond which sliding gains nothing
SET_DOWN = -0.01  # m: an object set on a region's surface is lowered this far past it (the hand stops on contact)
READY_TURN = 0.1  # rad: the hand starts down onto an object only once turned this close to its grasp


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


def _narrowest(v: lx.View, z: float) -> tuple[np.ndarray, float]:
    """(the horizontal direction (3,) across which the object is narrowest at height `z`, that width (m)): its
    collision boxes that reach within GRASP_BAND of it (a moka pot's body below its handle and spout), to close
    the fingers along; world x for a shapeless object."""
    if len(v.obj_points) < 8:
        return np.array([1.0, 0.0, 0.0]), FINGER_OPEN
    boxes = np.stack([lx._rotate(v.obj_quat, p) for p in v.obj_points]).reshape(-1, 8, 3) + v.obj_pos
    band = [b for b in boxes if b[:, 2].min() <= z + GRASP_BAND and b[:, 2].max() >= z - GRASP_BAND]
    pts = np.concatenate(band or list(boxes))[:, :2]  # (n, 2)
    dirs = [np.array([np.cos(a), np.sin(a), 0.0]) for a in np.linspace(0.0, np.pi, 24, endpoint=False)]
    widths = [float(np.ptp(pts @ d[:2])) for d in dirs]
    finger = lx._rotate(v.eef_quat, np.array([0.0, 1.0, 0.0]))
    near = [d for d, w in zip(dirs, widths) if w <= min(widths) + ROUND_TOL]  # a round one: the least turn
    return max(near, key=lambda d: abs(float(d @ finger))), min(widths)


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
            if not site.inside and isinstance(self.expert, _Carry):
                self.expert.gap = SET_DOWN  # onto a surface: lowered into contact (LIBERO's check wants it)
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


def expert_of(lenv: le.LiberoEnv) -> GoalExpert:
    """A fresh GoalExpert for `lenv`'s task (after a reset: the geometry is measured in the current state)."""
    goal = task_goal(lenv)
    geo = geometry_of(lenv, goal)
    return GoalExpert(plan_of(goal, geo), geo)
