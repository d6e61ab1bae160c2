"""libero-goal and libero-10: their suites (LIBERO's instructions, new held-out paraphrases), the GoalExpert's plan
read from a bddl goal, its dish-push route around other objects, the failure classes of goals of several
predicates, and (with the `libero` extra) the expert itself on LIBERO's init states, from scene states alone."""

from __future__ import annotations

import numpy as np
import pytest

from dit_policy.envs import libero_env as le
from dit_policy.envs import libero_geometry as lg
from dit_policy.envs import libero_goal_expert as gx
from dit_policy.envs import libero_skills as ls
from dit_policy.eval.failures import classify_goal
from dit_policy.eval.suites import get_suite, list_suites

EXTRA = "needs pip install -e '.[libero]'"
BOWL, DRAWER = "akita_black_bowl_1", "wooden_cabinet_1_top_level"


@pytest.mark.parametrize("name", ["libero-goal", "libero-10"])
def test_suites_use_libero_s_instructions_and_new_heldout_paraphrases(name: str) -> None:
    suite = get_suite(name)
    assert name in list_suites() and len(suite.tasks()) == 10 and suite.max_steps == le.MAX_STEPS[name]
    seen: set[str] = set()
    for task in suite.tasks():
        (train,), heldout = suite.instructions(task)
        assert task.endswith(train.replace(" ", "_"))  # LIBERO's names end with the instruction in words
        assert len(heldout) >= 2 and train not in heldout and not set(heldout) & seen
        seen |= {train, *heldout}
    assert suite.eval_seeds(suite.tasks()[0], 20) == list(range(20))


def _anchor(x: float, y: float, z: float, joint: str | None = None) -> lg.Anchor:
    return lg.Anchor(None, np.array([x, y, z]), joint, np.array([0.0, 1.0, 0.0]) if joint else np.zeros(3))


def _site(inside: bool, joint: str | None = None) -> lg.Site:
    a = _anchor(0.0, 0.2, 0.9, joint)
    return lg.Site(a, a, a, np.array([0.04, 0.04, 0.01]), inside, joint)


def _box(hx: float, hy: float, hz: float) -> np.ndarray:
    return np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])


def _geometry(sites: dict, points: dict | None = None) -> lg.Geometry:
    return lg.Geometry(points or {}, sites, {DRAWER: _anchor(0.0, -0.1, 1.0, DRAWER)}, {},
                       np.array([-0.66, 0.0, 0.9]))


def test_plan_opens_a_closed_drawer_first_places_then_closes_last() -> None:
    geo = _geometry({"wooden_cabinet_1_top_region": _site(True, DRAWER), "main_table_front_region": _site(False)})
    steps = gx.plan_of([["close", "wooden_cabinet_1_top_region"], ["in", BOWL, "wooden_cabinet_1_top_region"]], geo)
    assert [type(s).__name__ for s in steps] == ["OpenDrawer", "Place", "CloseDrawer"]
    assert steps[0].joint == steps[2].joint == DRAWER and (steps[1].obj, steps[1].target) == (BOWL, "wooden_cabinet_1_top_region")
    steps = gx.plan_of([["on", "plate_1", "main_table_front_region"], ["on", BOWL, "plate_1"]], geo)
    assert [type(s).__name__ for s in steps] == ["Push", "Place"]  # a plate is pushed to a table region
    assert [type(s).__name__ for s in gx.plan_of([["open", "wooden_cabinet_1_top_region"]], geo)] == ["OpenDrawer"]
    with pytest.raises(ValueError, match="no scripted skill.*'lift'"):
        gx.plan_of([["lift", BOWL]], geo)
    with pytest.raises(ValueError, match="no drawer or door joint for 'microwave_1'"):
        gx.plan_of([["close", "microwave_1"]], geo)


def test_tasks_without_a_scripted_expert_are_refused_in_one_line(tmp_path) -> None:
    from data_tools.libero_gen import generate_libero

    microwave = get_suite("libero-10").tasks()[9]
    with pytest.raises(ValueError, match="no scripted expert.*microwave.*leave it out"):
        generate_libero(tmp_path / "d", "libero-10", episodes_per_task=1, tasks=[microwave], progress=False)
    gx.check_scripted("libero-10", get_suite("libero-10").tasks()[:9])  # the other nine have one


def _scene(poses: dict) -> lg.Scene:
    return lg.Scene(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(2),
                    {n: (np.array(p, np.float64), np.array([0.0, 0.0, 0.0, 1.0])) for n, p in poses.items()},
                    dict.fromkeys(le.SCENE_JOINTS, 0.0))


def _sweep_clearance(route: list[np.ndarray], start: np.ndarray, scene: lg.Scene, geo: lg.Geometry) -> float:
    """The least gap (m) between the pushed plate's footprint and the cheese along the route's segments."""
    pts = [start, *route]
    r = ls._footprint("plate_1", scene, geo)
    return min(ls._rect_distance(a + (b - a) * f, scene.poses["cream_cheese_1"], geo.points["cream_cheese_1"]) - r
               for a, b in zip(pts, pts[1:]) for f in np.linspace(0.0, 1.0, 50))


def test_push_route_goes_round_an_object_in_the_way_and_straight_when_clear() -> None:
    plate, cheese = _box(0.07, 0.07, 0.01), _box(0.04, 0.02, 0.01)
    site = lg.Site(_anchor(0.0, 0.3, 0.9), _anchor(0.0, 0.3, 0.9), _anchor(0.0, 0.3, 0.9),
                   np.array([0.04, 0.04, 0.007]), False, None)
    geo = _geometry({"front": site}, {"plate_1": plate, "cream_cheese_1": cheese})
    start = np.array([0.0, 0.0])
    blocked = _scene({"plate_1": [0.0, 0.0, 0.9], "cream_cheese_1": [0.0, 0.15, 0.9]})  # right in the way
    route = ls.push_route("plate_1", site, blocked, geo)
    assert len(route) >= 2 and _sweep_clearance(route, start, blocked, geo) >= ls.PUSH_MARGIN - 0.005
    assert np.all(np.abs(route[-1] - [0.0, 0.3]) <= site.size[:2])  # ends inside the region
    clear = _scene({"plate_1": [0.0, 0.0, 0.9], "cream_cheese_1": [0.3, -0.2, 0.9]})
    assert len(ls.push_route("plate_1", site, clear, geo)) == 1  # nothing in the way: one straight push


def _states(moves: dict[str, np.ndarray], joints: dict[str, np.ndarray] | None = None, steps: int = 5) -> np.ndarray:
    s = np.zeros((steps, le.embodiment("scene")["state_dim"]))
    for name, path in moves.items():
        slot = le.scene_slot(name)
        s[:, slot.start] = 1.0
        s[:, slot.start + 1:slot.start + 4] = path
    j0 = len(le.STATE_NAMES) + len(le.SLOT) * len(le.SCENE_OBJECTS + le.SCENE_FIXTURES)
    for j, q in (joints or {}).items():
        s[:, j0 + le.SCENE_JOINTS.index(j)] = q
    return s


def test_failures_of_goals_of_several_predicates_name_the_unmet_one() -> None:
    still = np.zeros((5, 3))
    plate = np.tile([0.3, 0.0, 0.0], (5, 1))
    # the bowl never left the table: its grasp missed
    assert classify_goal(_states({BOWL: still, "plate_1": plate}), [["on", BOWL, "plate_1"]]) == "grasp missed"
    on_plate = np.linspace([0.0, 0.0, 0.0], [0.3, 0.0, 0.05], 5)
    drawer = "wooden_cabinet_1_middle_level"
    goal = [["on", BOWL, "plate_1"], ["open", "wooden_cabinet_1_middle_region"]]
    # the bowl made it, the drawer did not move / moved a little
    assert classify_goal(_states({BOWL: on_plate, "plate_1": plate}), goal) == "joint untouched"
    part = {drawer: np.linspace(0.0, -0.05, 5)}
    assert classify_goal(_states({BOWL: on_plate, "plate_1": plate}, part), goal) == "joint short"


def _libero():
    pytest.importorskip("libero.libero", reason=EXTRA)


@pytest.mark.parametrize("suite,task", [("libero-goal", "turn_on_the_stove"),
                                        ("libero-goal", "open_the_middle_drawer_of_the_cabinet")])
def test_goal_expert_succeeds_from_scene_states_alone(suite: str, task: str) -> None:
    _libero()
    lenv = le.make_env(suite, task, "scene")
    try:
        state = le.reset(lenv, 0)
        expert = gx.expert_of(lenv)
        ok = False
        for _ in range(le.MAX_STEPS[suite]):
            scene = gx.scene_of(state)  # the policy's own 264-D state, nothing read from the env
            np.testing.assert_allclose(scene.eef_pos, gx.scene_now(lenv).eef_pos, atol=1e-6)
            state, ok = le.step(lenv, expert.act(scene))
            if ok:
                break
        assert ok, f"the expert failed '{task}' from init state 0 (at step {expert.k}: {expert.step.name})"
    finally:
        lenv.env.close()
