"""LIBERO: the libero-object suite's protocol (init states for evaluation, sampled layouts for demos, disjoint),
its paraphrases, the embodiment spec shared by `dit-data convert hdf5` of LIBERO's datasets and by generated
demos, and (with the `libero` extra) the env backend: reset to an init state, the state layouts (the
task-independent scene layout gives two tasks of one scene the same state), stepping, LIBERO's success check,
upright cameras, and one generated demo."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from data_tools.convert import ConvertOptions, convert
from data_tools.shards import read_dataset
from dit_policy.envs import libero_env as le
from dit_policy.eval.suites import get_suite, list_suites
from tests.data_tools.test_convert_hdf5 import write_libero

EXTRA = "needs pip install -e '.[libero]'"
SUITE = "libero-object"
TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def _libero():
    pytest.importorskip("libero.libero", reason=EXTRA)


# --- without the extra ----------------------------------------------------------------------------------


def test_eval_uses_init_states_and_demos_sampled_layouts_disjoint() -> None:
    suite = get_suite(SUITE)
    assert SUITE in list_suites() and suite.max_steps == 280 and len(suite.tasks()) == 10
    for task in suite.tasks():
        assert suite.eval_seeds(task, 50, 7) == list(range(50))  # LIBERO's first N init states
        demos = {s for seed in (0, 1, 50, 99) for s in suite.demo_seeds(task, 4000, seed)}
        assert len(demos) == 4 * 4000 and min(demos) >= le.TRAIN_SEED_BASE
    every = [s for t in suite.tasks() for seed in range(100) for s in suite.demo_seeds(t, 3, seed)]
    assert len(set(every)) == len(every)  # no two tasks or dataset seeds share a demo start
    with pytest.raises(ValueError, match="50 init states"):
        suite.eval_seeds(TASK, 51)
    with pytest.raises(ValueError, match="init state index"):
        le.reset(None, 50)  # neither an init state nor a demo seed: refused before any env is touched


@pytest.mark.parametrize("name", ["libero-object", "libero-spatial"])
def test_instructions_are_libero_s_and_heldout_paraphrases_are_new(name: str) -> None:
    suite = get_suite(name)
    seen: set[str] = set()
    for task in suite.tasks():
        train, heldout = suite.instructions(task)
        assert train == (task.replace("_", " "),)  # LIBERO's instruction is its task name in words
        assert len(heldout) >= 2 and not set(heldout) & set(train) and not set(heldout) & seen
        seen |= set(heldout) | set(train)


def test_converted_libero_hdf5_gets_the_env_spec_upright_cameras(tmp_path: Path) -> None:
    src = tmp_path / "libero_object"
    src.mkdir()
    arrays = write_libero(src / f"{TASK}_demo.hdf5", {"demo_0": 4, "demo_1": 3}, TASK.replace("_", " "))
    manifest = convert("hdf5", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    _, episodes = read_dataset(tmp_path / "out")
    emb, spec = manifest["embodiment"], le.embodiment()
    for key in ("name", "state_dim", "action_dim", "state_names", "action_names", "fps", "action_space"):
        assert emb[key] == spec[key], key
    assert [c["name"] for c in emb["cameras"]] == list(le.CAMERAS)  # the env's camera names
    assert manifest["tasks"] == [TASK] and manifest["instructions"][TASK]["train"] == [TASK.replace("_", " ")]
    assert get_suite(SUITE).tasks()[0] == TASK  # the same task names as the suite
    for name, a in arrays.items():
        ep = episodes[f"{TASK}_demo__{name}"]
        state = np.concatenate([a["ee_pos"], a["ee_ori"], a["gripper_states"]], 1).astype(np.float32)
        np.testing.assert_array_equal(ep["state"], state)
        np.testing.assert_array_equal(ep["frames"]["agentview"], a["agentview_rgb"][:, ::-1])  # upright
        np.testing.assert_array_equal(ep["frames"]["robot0_eye_in_hand"], a["eye_in_hand_rgb"][:, ::-1])
    # a file that says its frames are upright already keeps them; an explicit --embodiment keeps the old spec
    import h5py

    with h5py.File(src / f"{TASK}_demo.hdf5", "a") as f:
        f["data"].attrs["macros_image_convention"] = "opencv"
    convert("hdf5", src, tmp_path / "out2", ConvertOptions(codec="png"), progress=False)
    _, eps2 = read_dataset(tmp_path / "out2")
    np.testing.assert_array_equal(eps2[f"{TASK}_demo__demo_0"]["frames"]["agentview"],
                                  arrays["demo_0"]["agentview_rgb"])
    other = convert("hdf5", src, tmp_path / "out3", ConvertOptions(codec="png", embodiment="mine"), progress=False)
    assert other["embodiment"]["name"] == "mine" and "agentview_rgb" in [c["name"] for c in other["embodiment"]["cameras"]]


def test_state_layouts_extend_the_proprio_spec_each_under_its_own_name() -> None:
    plain, scene, privileged = (le.embodiment(lay) for lay in ("proprio", "scene", "privileged"))
    assert plain["state_dim"] == 8 and plain["action_dim"] == 7 and plain["name"] == "panda_libero"
    assert scene["state_names"][:8] == privileged["state_names"][:8] == plain["state_names"]
    n_slots = len(le.SCENE_OBJECTS) + len(le.SCENE_FIXTURES)
    assert scene["state_dim"] == 8 + 8 * n_slots + len(le.SCENE_JOINTS) and privileged["state_dim"] == 8 + 7 * 2
    assert len({plain["name"], scene["name"], privileged["name"]}) == 3  # a policy cannot mix layouts by accident
    assert "privileged" in privileged["name"] and le.layout_of(scene["name"]) == "scene"
    assert list(le.SCENE_OBJECTS) == sorted(le.SCENE_OBJECTS) and list(le.SCENE_JOINTS) == sorted(le.SCENE_JOINTS)
    with pytest.raises(ValueError, match="state layout 'objects'"):
        le.embodiment("objects")


def test_generate_by_suite_name_fixes_the_suite() -> None:
    from data_tools.generate import generator_of

    module, fixed = generator_of(SUITE)
    assert module.NAME == "libero" and fixed == {"suite": SUITE}


# --- with the extra -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lenv():
    _libero()
    env = le.make_env(SUITE, TASK, "privileged", raw_cameras=True, image_size=64)
    yield env
    env.env.close()


@pytest.mark.parametrize("name", ["libero-object", "libero-spatial", "libero-goal", "libero-10"])
def test_suite_matches_libero_s_benchmark(name: str) -> None:
    _libero()
    suite = get_suite(name)
    assert le.suite_tasks(name) == tuple((t, suite.instructions(t)[0][0]) for t in suite.tasks())
    assert suite.max_steps == le.MAX_STEPS[name] and name in list_suites()


def test_reset_to_an_init_state_layout_step_and_success(lenv) -> None:
    state = le.reset(lenv, 3)
    assert state.shape == (22,) and state.dtype == np.float32
    np.testing.assert_allclose(state[:3], lenv.obs["robot0_eef_pos"], atol=1e-6)
    obj, basket = lenv.objects_of_interest
    assert (obj, basket) == ("alphabet_soup_1", "basket_1")
    np.testing.assert_allclose(state[8:11], lenv.obs[f"{obj}_pos"], atol=1e-6)
    np.testing.assert_allclose(state[15:18], lenv.obs[f"{basket}_pos"], atol=1e-6)
    again = le.reset(lenv, 3)
    np.testing.assert_allclose(again, state, atol=1e-3)  # an init state is a fixed scene (gripper: ~0.2 mm)
    assert np.abs(le.reset(lenv, 4)[8:] - state[8:]).max() > 1e-3  # another init state, another scene
    le.reset(lenv, 3)
    z0 = lenv.obs["robot0_eef_pos"][2]
    for _ in range(5):
        state, success = le.step(lenv, np.array([0, 0, 1, 0, 0, 0, -1], np.float32))  # up
        assert not success
    assert state[2] > z0 + 0.02
    # LIBERO's own check: the soup can put into the basket by hand counts as success
    sim = lenv.env.sim
    joint = lenv.env.env.objects_dict[obj].joints[-1]
    qpos = sim.data.get_joint_qpos(joint).copy()
    qpos[:3] = np.asarray(lenv.obs[f"{basket}_pos"]) + np.array([0, 0, 0.06])
    sim.data.set_joint_qpos(joint, qpos)
    sim.forward()
    successes = [le.step(lenv, le.NOOP_ACTION)[1] for _ in range(15)]
    assert successes[-1]


def test_cameras_are_upright(lenv) -> None:
    le.reset(lenv, 0)
    raw = lenv.obs["agentview_image"].astype(np.float64)  # what LIBERO hands out: bottom-up rows
    renderer = le.make_renderer(lenv, ["agentview", "robot0_eye_in_hand"], 64)
    frames = renderer.render()
    assert frames["agentview"].shape == (64, 64, 3) and frames["agentview"].dtype == np.uint8
    ours = frames["agentview"].astype(np.float64)
    assert np.abs(ours - raw[::-1]).mean() < 2.0  # the raw frame turned upright, up to render settings
    assert np.abs(ours - raw).mean() > 10.0  # and not the raw one
    renderer.close()


def test_demo_seeds_give_new_layouts(lenv) -> None:
    """A demo start is LIBERO's sampler's, not one of the 50 init states: the can sits elsewhere."""
    can = le.reset(lenv, le.demo_seed(0, 0, 0))[8:11]
    inits = []
    for k in range(50):
        inits.append(np.asarray(lenv.env.set_init_state(lenv.init_states[k])["alphabet_soup_1_pos"]))
    assert np.linalg.norm(np.stack(inits) - can, axis=1).min() > 1e-3
    np.testing.assert_allclose(le.reset(lenv, le.demo_seed(0, 0, 0))[8:11], can, atol=1e-5)  # seeded


def test_generate_keeps_successful_expert_demos(tmp_path: Path) -> None:
    _libero()
    from data_tools.libero_gen import generate_libero

    manifest = generate_libero(tmp_path / "d", SUITE, episodes_per_task=1, tasks=[TASK], extra_steps=0,
                               state="scene", progress=False)
    _, episodes = read_dataset(tmp_path / "d")
    assert manifest["embodiment"]["name"] == "panda_libero_scene" and manifest["num_episodes"] == 1
    ep = next(iter(episodes.values()))
    assert ep["meta"]["seed"] >= le.TRAIN_SEED_BASE and ep["meta"]["success_step"] == len(ep["action"]) - 1
    assert ep["state"].shape[1] == le.embodiment("scene")["state_dim"] and ep["action"].shape[1] == 7
    can, basket = (le.scene_pose(ep["state"][-1], n)[0] for n in ("alphabet_soup_1", "basket_1"))
    assert np.linalg.norm(can[:2] - basket[:2]) < 0.1  # the scene state saw the can end up in the basket and np.abs(ep["action"]).max() <= 1.0
    assert json.loads(json.dumps(manifest["instructions"]))[TASK]["heldout"] == list(
        get_suite(SUITE).instructions(TASK)[1])


def test_the_suite_evaluates_a_policy_on_the_state_layout_it_serves() -> None:
    suite = get_suite(SUITE)

    class Serves:
        def __init__(self, *names: str) -> None:
            self.embodiment_names = list(names)

    assert suite.policy_embodiment(Serves("panda_libero"))["state_dim"] == 8
    assert suite.policy_embodiment(Serves("panda_libero_privileged"))["state_dim"] == 22
    assert suite.policy_embodiment(Serves("panda_libero_scene"))["name"] == "panda_libero_scene"
    assert suite.policy_embodiment(Serves("panda_libero", "panda_libero_scene"))["name"] == "panda_libero"
    assert suite.policy_embodiment(Serves("panda_libero_privileged", "panda_libero_scene"))["name"] == (
        "panda_libero_scene")  # the privileged layout only when nothing else is served
    assert suite.policy_embodiment(suite.expert())["name"] == "panda_libero_scene"
    mt10 = get_suite("metaworld-mt10")  # its own layouts: full (also for a policy serving none), proprio
    assert mt10.policy_embodiment(Serves("x")) == mt10.embodiment
    assert mt10.policy_embodiment(Serves("sawyer_metaworld_proprio"))["state_dim"] == 8


def test_a_worker_env_is_re_aimed_at_another_task_and_its_renderer_follows() -> None:
    _libero()
    backend = get_suite(SUITE).make_backend()
    other = get_suite(SUITE).tasks()[1]
    assert backend.env_kind(TASK) == backend.env_kind(other)  # idle envs are reused across tasks
    lenv = backend.make_env(TASK)
    try:
        backend.reset(lenv, 0)
        renderer = backend.make_renderer(lenv, ["agentview"], 32)
        before = renderer.render()["agentview"]
        backend.retarget(lenv, other)
        state = backend.reset(lenv, 0)
        assert lenv.task == other and lenv.objects_of_interest[0] == "cream_cheese_1" and state.shape == (8,)
        after = renderer.render()["agentview"]  # rebuilt on the new scene
        assert after.shape == (32, 32, 3) and np.abs(after.astype(float) - before).mean() > 1.0
        renderer.close()
    finally:
        lenv.env.close()


def test_the_scene_vocabulary_covers_every_object_and_fixture_of_the_four_suites() -> None:
    _libero()
    import os

    from libero.libero import get_libero_path
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    seen: set[str] = set()
    for suite in le.SUITES:
        bench = le._benchmark(suite)
        for i in range(bench.n_tasks):
            info = bench.get_task(i)
            problem = robosuite_parse_problem(os.path.join(get_libero_path("bddl_files"), info.problem_folder,
                                                           info.bddl_file))
            for group in ("objects", "fixtures"):
                seen |= {n for names in problem[group].values() for n in names}
    seen.discard("main_table")  # the arena's table, the same in every scene
    seen -= {"kitchen_table", "living_room_table", "study_table", "floor"}
    assert seen == set(le.SCENE_OBJECTS) | set(le.SCENE_FIXTURES)


def test_two_tasks_of_one_scene_give_the_same_scene_state_for_the_same_layout() -> None:
    """libero-goal's tasks share one scene: the scene state of one layout must not say which task is asked."""
    _libero()
    tasks = [t for t, _ in le.suite_tasks("libero-goal")]
    drawer, stove = tasks[0], tasks[7]  # open the middle drawer; turn on the stove: other goal objects
    a, b = le.make_env("libero-goal", drawer, "scene"), le.make_env("libero-goal", stove, "scene")
    try:
        assert a.objects_of_interest != b.objects_of_interest and a.unperceived == b.unperceived == []
        # LIBERO's init states hold the free objects and joints; the fixtures are re-placed at every reset
        # (~1 cm apart between two resets), so B's fixtures are moved to A's for the same layout
        a.env.reset()
        b.env.reset()
        model_a, model_b = a.env.sim.model, b.env.sim.model
        for name in a.env.env.fixtures_dict:
            ida, idb = (m.body_name2id(a.env.env.fixtures_dict[name].root_body) for m in (model_a, model_b))
            model_b.body_pos[idb], model_b.body_quat[idb] = model_a.body_pos[ida], model_a.body_quat[ida]
        states = []
        for lenv in (a, b):
            lenv.obs = lenv.env.set_init_state(a.init_states[5])  # task A's layout in both envs
            states.append(le.state_of(lenv))
        np.testing.assert_allclose(states[0], states[1], atol=1e-6)
        bowl, q = le.scene_pose(states[0], "akita_black_bowl_1")
        np.testing.assert_allclose(bowl, a.obs["akita_black_bowl_1_pos"], atol=1e-6)
        np.testing.assert_allclose(np.abs(q @ a.obs["akita_black_bowl_1_quat"]), 1.0, atol=1e-6)
        with pytest.raises(ValueError, match="'basket_1' is not in this scene"):
            le.scene_pose(states[0], "basket_1")
        a.obs = a.env.set_init_state(a.init_states[6])  # another layout, another state
        assert np.abs(le.state_of(a) - states[0]).max() > 1e-3
        # the middle drawer's joint is in the state: open it by hand and the state follows
        sim = a.env.sim
        sim.data.set_joint_qpos("wooden_cabinet_1_middle_level", -0.1)
        sim.forward()
        k = le.SCENE_STATE_NAMES.index("wooden_cabinet_1_middle_level_qpos")
        assert abs(le.scene_state(a)[k] + 0.1) < 1e-6
    finally:
        a.env.close()
        b.env.close()


def test_the_spatial_expert_moves_the_bowl_it_is_told_in_a_generated_demo(tmp_path: Path) -> None:
    """libero-spatial: the bowl the instruction locates (here on the cookie box) ends on the plate."""
    _libero()
    from data_tools.libero_gen import generate_libero

    task = get_suite("libero-spatial").tasks()[3]
    assert "cookie_box" in task
    manifest = generate_libero(tmp_path / "d", "libero-spatial", episodes_per_task=1, tasks=[task],
                               extra_steps=0, state="scene", progress=False)
    ep = next(iter(read_dataset(tmp_path / "d")[1].values()))
    assert manifest["provenance"]["failed_episodes"] == {task: 0} and ep["meta"]["instruction"] == (
        task.replace("_", " "))
    first, last = ep["state"][0], ep["state"][-1]
    bowl0, bowl1, plate = (le.scene_pose(s, n)[0] for s, n in ((first, "akita_black_bowl_1"),
                                                              (last, "akita_black_bowl_1"), (last, "plate_1")))
    assert np.linalg.norm(bowl1[:2] - plate[:2]) < 0.05 < np.linalg.norm(bowl0[:2] - plate[:2])
    other = le.scene_pose(last, "akita_black_bowl_2")[0]  # the other bowl stays where it was (at rest)
    np.testing.assert_allclose(other, le.scene_pose(first, "akita_black_bowl_2")[0], atol=0.01)


def test_a_sampled_layout_is_at_rest_after_reset() -> None:
    """LIBERO's sampler can place an object in the air; a demo start waits until everything has landed."""
    _libero()
    task = get_suite("libero-spatial").tasks()[3]
    lenv = le.make_env("libero-spatial", task, "scene")
    try:
        le.reset(lenv, le.demo_seed(0, 3, 0))
        names = list(lenv.env.env.objects_dict)
        before = np.stack([lenv.obs[f"{n}_pos"] for n in names])
        for _ in range(5):
            le.step(lenv, le.NOOP_ACTION)
        after = np.stack([lenv.obs[f"{n}_pos"] for n in names])
        assert np.abs(after - before).max() < 5 * le.AT_REST
    finally:
        lenv.env.close()


def test_dit_eval_runs_the_spatial_expert_on_scene_states(tmp_path: Path, capsys) -> None:
    _libero()
    from dit_policy.eval import cli

    task = get_suite("libero-spatial").tasks()[0]
    argv = ["--policy", "expert", "--suite", "libero-spatial", "--tasks", task, "--episodes-per-task", "2",
            "--workers", "1", "--no-heldout", "--no-swap", "--no-progress", "--out", str(tmp_path)]
    cli.run(argv)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["per_task"] == {task: 1.0} and report["embodiment"] == "panda_libero_scene"
    assert report["failures"]["total"] == dict.fromkeys(report["failures"]["classes"], 0)  # scene states: analysed
    assert [e["failure"] for e in report["episodes"]] == [None, None]
