"""Tests of the OGBench scene env helpers (dit_policy.envs.ogbench_env) and its play-data generator."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ogbench")

import webdataset as wds  # noqa: E402

from data_tools.ogbench_gen import SUBTASK_WEIGHTS, generate_ogbench  # noqa: E402
from data_tools.shards import load_manifest, shard_paths  # noqa: E402
from dit_policy.envs import ogbench_env as og  # noqa: E402
from dit_policy.envs import ogbench_oracle as oracle_mod  # noqa: E402

PREREQUISITES = og.PREREQUISITES
TRIES = 3  # the oracles are noisy scripts (~90-100% per subtask); a subtask must succeed in one of these


@pytest.fixture(scope="module")
def env():
    return og.make_env()


@pytest.fixture(scope="module")
def oracles(env):
    return oracle_mod.make_oracles(env, "plan")


def test_vocabulary_and_embodiment() -> None:
    assert set(og.INSTRUCTIONS) == set(og.SUBTASKS) == set(og.ORACLE_FAMILY) == set(SUBTASK_WEIGHTS)
    train = [s for t in og.SUBTASKS for s in og.instructions(t, "train")]
    heldout = [s for t in og.SUBTASKS for s in og.instructions(t, "heldout")]
    assert all(
        len(og.instructions(t, "train")) >= 3 and len(og.instructions(t, "heldout")) >= 2 for t in og.SUBTASKS
    )
    assert len(set(train)) == len(train) and len(set(heldout)) == len(heldout)
    assert not set(train) & set(heldout)
    emb = og.EMBODIMENT
    assert emb["name"] == "ur5e_ogbench_scene" and emb["action_dim"] == 5 and emb["cameras"] == []
    assert len(emb["state_names"]) == emb["state_dim"] and len(emb["action_names"]) == emb["action_dim"]
    train_seeds = {og.episode_seed("train", s, e) for s in (0, 98) for e in (0, 9_999_999)}
    eval_seeds = {og.episode_seed("eval", s, e) for s in (0, 98) for e in (0, 9_999_999)}
    assert max(train_seeds) < min(eval_seeds)
    with pytest.raises(ValueError, match="split"):
        og.episode_seed("test", 0, 0)
    with pytest.raises(ValueError, match="subtask"):
        og.subtask_success(og.SceneState(np.zeros(3), (0, 0), 0.0, 0.0, False), "fly")


def test_reset_is_deterministic_per_seed(env) -> None:
    seed_a, seed_b = og.episode_seed("train", 0, 0), og.episode_seed("train", 0, 1)
    a1, _ = og.reset(env, seed_a)
    og.step(env, np.ones(5, np.float32))  # state left behind must not leak into the next reset
    a2, _ = og.reset(env, seed_a)
    b, _ = og.reset(env, seed_b)
    assert a1.dtype == np.float32 and a1.shape == (og.EMBODIMENT["state_dim"],)
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(a1, b)


def test_observation_layout_matches_state_names(env) -> None:
    state, _ = og.reset(env, og.episode_seed("train", 0, 2))
    state, _ = og.set_scene(
        env, cube_xyz=(0.4, 0.1, 0.02), button_states=(1, 0), drawer_pos=-0.1, window_pos=0.05
    )
    names = og.EMBODIMENT["state_names"]
    at = {n: state[i] for i, n in enumerate(names)}
    np.testing.assert_allclose([at["cube_x_x10"], at["cube_y_x10"]], [(0.4 - 0.425) * 10, 1.0], atol=1e-5)
    assert (at["button0_state1"], at["button1_state0"]) == (1.0, 1.0)
    np.testing.assert_allclose([at["drawer_pos_x18"], at["window_pos_x15"]], [-1.8, 0.75], atol=1e-5)
    s = og.scene_state(env)
    assert s.button_states == (1, 0) and not s.cube_in_drawer
    feasible = og.feasible_subtasks(s)
    assert "open_drawer" in feasible and "close_drawer" in feasible and "lock_drawer" in feasible
    assert "open_window" not in feasible and "close_window" not in feasible  # window locked
    assert "put_cube_in_drawer" not in feasible  # drawer only half open


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_action_noise_is_executed_but_not_recorded(env, monkeypatch, noise: float) -> None:
    """DART-style demos: the env executes the oracle's action plus N(0, noise) (clipped); the rollout records the
    oracle's own action. Without noise the two are the same array values."""
    executed: list[np.ndarray] = []
    real_step = oracle_mod.step

    def spy(e, action):
        executed.append(np.asarray(action).copy())
        return real_step(e, action)

    monkeypatch.setattr(oracle_mod, "step", spy)
    markov = oracle_mod.make_oracles(env, "markov")
    og.reset(env, 3)
    state, _ = og.set_scene(env, **PREREQUISITES["open_drawer"])
    with oracle_mod.seeded_global_rng(3):
        r, _ = oracle_mod.run_subtask(env, markov, "open_drawer", state, np.random.default_rng(3), action_noise=noise)
    diff = np.stack(executed) - r.actions  # (T, 5)
    assert len(executed) == len(r.actions) >= 20
    inner = np.abs(r.actions) < 0.5  # entries whose noise the [-1, 1] clip rarely cuts
    if noise == 0.0:
        assert np.array_equal(np.stack(executed), r.actions)
    else:
        assert 0.5 * noise < diff[inner].std() < 1.5 * noise and abs(diff[inner].mean()) < 0.5 * noise
    with pytest.raises(ValueError, match="action_noise must be >= 0"):
        oracle_mod.run_subtask(env, markov, "open_drawer", state, np.random.default_rng(0), action_noise=-0.1)


def test_relative_layout_matches_the_simulator(env) -> None:
    """relative_state's cube and handle offsets equal the simulator's sites minus the pinch site (x10), for
    random scenes and every drawer/window position; the yaw term is 4 x (cube - gripper yaw)."""
    u = env.unwrapped
    spec = og.embodiment("relative")
    assert spec["name"] == "ur5e_ogbench_scene_relative" and spec["state_dim"] == 51 == len(spec["state_names"])
    assert og.layout_of(spec["name"]) == "relative" and og.layout_of("ur5e_ogbench_scene") == "scene"
    for seed, drawer, window in ((0, 0.0, 0.0), (1, -0.16, 0.2), (2, -0.05, 0.13)):
        og.reset(env, seed)
        state, _ = og.set_scene(env, drawer_pos=drawer, window_pos=window)
        rel = og.layout_state("relative", state)
        assert rel.shape == (51,) and np.array_equal(rel[:40], state)
        eef = u._data.site_xpos[u._pinch_site_id]
        for sl, pos in ((slice(40, 43), u._data.joint("object_joint_0").qpos[:3]),
                        (slice(45, 48), u._data.site_xpos[u._drawer_site_id]),
                        (slice(48, 51), u._data.site_xpos[u._window_site_id])):
            np.testing.assert_allclose(rel[sl], (pos - eef) * 10, atol=5e-3)
        d = np.arctan2(state[26], state[25]) - np.arctan2(state[16], state[15])
        np.testing.assert_allclose(rel[43:45], [np.cos(4 * d), np.sin(4 * d)], atol=1e-5)
    batch = np.stack([state, state])[None]  # (1, 2, 40)
    assert og.relative_state(batch).shape == (1, 2, 51)
    assert np.array_equal(og.layout_state("scene", state), state)
    with pytest.raises(ValueError, match="state layout 'objects'"):
        og.embodiment("objects")
    with pytest.raises(ValueError, match=r"expected OGBench states \[\.\.\., 40\]"):
        og.relative_state(rel)
    with pytest.raises(ValueError, match="not an OGBench scene embodiment"):
        og.layout_of("panda_libero")


@pytest.mark.parametrize("subtask", og.SUBTASKS)
def test_oracle_reaches_success(env, oracles, subtask: str) -> None:
    for attempt in range(TRIES):
        seed = og.episode_seed("eval", 1, og.SUBTASKS.index(subtask) * 10 + attempt)
        with oracle_mod.seeded_global_rng(seed):
            og.reset(env, seed)
            state, _ = og.set_scene(env, **PREREQUISITES[subtask])
            assert subtask in og.feasible_subtasks(env) and not og.subtask_success(env, subtask)
            result, _ = oracle_mod.run_subtask(env, oracles, subtask, state, np.random.default_rng(seed))
        assert len(result.actions) <= oracle_mod.MAX_SUBTASK_STEPS
        assert result.actions.dtype == np.float32 and np.abs(result.actions).max() <= 1.0
        if result.success:
            assert og.subtask_success(env, subtask)
            return
    pytest.fail(f"{subtask}: oracle failed {TRIES} times in a row")


@pytest.mark.parametrize("task_id", [1, 4])
def test_eval_task_chain_reaches_ogbench_goal(env, oracles, task_id: int) -> None:
    chain = og.eval_task_subtasks(task_id)
    for attempt in range(TRIES):
        seed = og.episode_seed("eval", 2, task_id * 10 + attempt)
        with oracle_mod.seeded_global_rng(seed):
            rng = np.random.default_rng(seed)
            og.reset(env, seed)
            state, _ = og.set_eval_task_scene(env, task_id)
            assert not og.eval_task_goal_reached(env, task_id)
            for subtask in chain:
                assert subtask in og.feasible_subtasks(env)
                result, state = oracle_mod.run_subtask(env, oracles, subtask, state, rng)
                if not result.success:
                    break
            else:
                assert og.eval_task_goal_reached(env, task_id)
                return
    pytest.fail(f"task {task_id}: chain {chain} failed {TRIES} times in a row")


def test_goal_rule_matches_ogbench_task_mode() -> None:
    env = og.make_env(mode="task")
    for task_id in range(1, 6):
        og.reset(env, og.episode_seed("eval", 0, task_id), task_id=task_id)
        assert env.unwrapped.cur_task_id == task_id
        assert not og.eval_task_goal_reached(env, task_id)
        goal = og.eval_task_info(task_id)["goal"]
        og.set_scene(
            env,
            cube_xyz=goal["block_xyzs"][0] + np.array([0.02, -0.02, 0.0]),  # inside OGBench's 4 cm ball
            button_states=tuple(goal["button_states"]),
            drawer_pos=goal["drawer_pos"],
            window_pos=goal["window_pos"],
        )
        cube, buttons, drawer, window = env.unwrapped._compute_successes()
        assert all(cube) and all(buttons) and drawer and window
        assert og.eval_task_goal_reached(env, task_id)


def test_eval_tasks_are_described() -> None:
    for task_id in range(1, 6):
        chain = og.eval_task_subtasks(task_id)
        assert chain is not None and all(t in og.SUBTASKS for t in chain)
        assert og.eval_task_info(task_id)["task_name"] == og.EVAL_TASKS[task_id][0]
        words = og.eval_task_instructions(task_id)
        assert words == [og.instructions(t, "heldout")[0] for t in chain]
    with pytest.raises(ValueError, match="task_id"):
        og.eval_task_subtasks(6)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("og") / "scene_tiny"
    generate_ogbench(
        out, episodes=2, workers=1, seed=0, subtasks_per_episode=3, episodes_per_shard=1, progress=False
    )
    return out


def test_generated_shards_read_back(dataset: Path) -> None:
    manifest = load_manifest(dataset)
    assert manifest["embodiment"]["action_dim"] == 5 and manifest["embodiment"]["state_dim"] == 40
    assert manifest["num_episodes"] == 2 and len(manifest["shards"]) == 2
    assert manifest["tasks"] == list(og.SUBTASKS)
    assert manifest["provenance"]["ogbench_version"] and manifest["provenance"]["episodes_per_second"] > 0
    for t in og.SUBTASKS:
        assert manifest["instructions"][t] == {
            "train": list(og.instructions(t, "train")),
            "heldout": list(og.instructions(t, "heldout")),
        }
    samples = list(wds.WebDataset(shard_paths(dataset), shardshuffle=False).decode())
    assert len(samples) == 2 and len({s["__key__"] for s in samples}) == 2
    frames = 0
    for s in samples:
        meta, state, action = s["meta.json"], s["state.npy"], s["action.npy"]
        T = len(state)
        frames += T
        assert state.dtype == np.float32 and state.shape == (T, 40)
        assert action.dtype == np.float32 and action.shape == (T, 5) and np.abs(action).max() <= 1.0
        assert meta["length"] == T and meta["task"] == "scene" and meta["fps"] == 20
        assert meta["embodiment"] == "ur5e_ogbench_scene" and meta["dataset"] == "ogbench_scene"
        segs = meta["segments"]
        assert 1 <= len(segs) <= 3 and meta["instruction"] == segs[0]["instruction"]
        assert segs[0]["start"] == 0 and segs[-1]["end"] == T
        for a, b in zip(segs, segs[1:]):
            assert a["end"] == b["start"]
        for seg in segs:
            assert 0 <= seg["start"] < seg["end"] <= T
            assert seg["instruction"] in og.instructions(seg["subtask"], "train")
    assert frames == manifest["num_frames"]


def test_relative_layout_dataset_extends_the_scene_states(tmp_path: Path, dataset: Path) -> None:
    """state_layout="relative" writes the same episodes, each state followed by its relative features."""
    out = generate_ogbench(tmp_path / "rel", episodes=1, workers=1, seed=0, subtasks_per_episode=3,
                           progress=False, state_layout="relative")
    assert out["embodiment"]["name"] == "ur5e_ogbench_scene_relative" and out["embodiment"]["state_dim"] == 51
    assert out["provenance"]["state_layout"] == "relative"
    first = lambda root: next(iter(wds.WebDataset(shard_paths(root), shardshuffle=False).decode()))  # noqa: E731
    rel, base = first(tmp_path / "rel"), first(dataset)
    assert rel["meta.json"]["embodiment"] == "ur5e_ogbench_scene_relative"
    assert rel["meta.json"]["segments"] == base["meta.json"]["segments"]
    assert np.array_equal(rel["state.npy"], og.relative_state(base["state.npy"]))
    assert np.array_equal(rel["action.npy"], base["action.npy"])
    with pytest.raises(ValueError, match="state layout 'objects'"):
        generate_ogbench(tmp_path / "bad", episodes=1, workers=1, progress=False, state_layout="objects")


def test_proprio_layout_dataset_keeps_the_robots_own_dims(tmp_path: Path, dataset: Path) -> None:
    """state_layout="proprio" writes the same episodes with only the arm's and gripper's 19 dims: no cube,
    button, drawer or window entry, so a camera policy sees the scene in its images only."""
    spec = og.embodiment("proprio")
    assert spec["name"] == "ur5e_ogbench_scene_proprio" and spec["state_dim"] == 19 == len(spec["state_names"])
    assert og.layout_of(spec["name"]) == "proprio"
    assert not any(n.split("_")[0] in ("cube", "button0", "button1", "drawer", "window")
                   for n in spec["state_names"])
    out = generate_ogbench(tmp_path / "pro", episodes=1, workers=1, seed=0, subtasks_per_episode=3,
                           progress=False, state_layout="proprio")
    assert out["embodiment"]["name"] == "ur5e_ogbench_scene_proprio" and out["embodiment"]["state_dim"] == 19
    first = lambda root: next(iter(wds.WebDataset(shard_paths(root), shardshuffle=False).decode()))  # noqa: E731
    pro, base = first(tmp_path / "pro"), first(dataset)
    assert pro["meta.json"]["segments"] == base["meta.json"]["segments"]
    assert np.array_equal(pro["state.npy"], base["state.npy"][:, :19])
    assert np.array_equal(pro["action.npy"], base["action.npy"])
    with pytest.raises(ValueError, match=r"expected OGBench states \[\.\.\., 40\]"):
        og.layout_state("proprio", pro["state.npy"])
    from dit_policy.eval.suites.ogbench_scene import OGBenchOraclePolicy

    with pytest.raises(ValueError, match="unknown embodiment 'ur5e_ogbench_scene_proprio'"):
        OGBenchOraclePolicy().select_embodiment("ur5e_ogbench_scene_proprio")  # the oracle needs the scene


def test_heldout_instructions_never_in_shards(dataset: Path) -> None:
    heldout = [s.encode() for t in og.SUBTASKS for s in og.instructions(t, "heldout")]
    for path in shard_paths(dataset):
        with tarfile.open(path) as tf:
            for member in tf:
                data = tf.extractfile(member).read()
                assert not any(h in data for h in heldout), member.name
                if member.name.endswith("meta.json"):
                    assert json.loads(data)["embodiment"] == "ur5e_ogbench_scene"


def test_generate_rejects_bad_arguments(tmp_path: Path, dataset: Path) -> None:
    with pytest.raises(ValueError, match="env"):
        generate_ogbench(tmp_path / "a", env="kitchen", episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        generate_ogbench(tmp_path / "b", episodes=0)
    with pytest.raises(ValueError, match="subtasks_per_episode"):
        generate_ogbench(tmp_path / "c", episodes=1, subtasks_per_episode=0)
    with pytest.raises(FileExistsError):
        generate_ogbench(dataset, episodes=1, workers=1, progress=False)


@pytest.mark.slow
def test_generation_is_independent_of_worker_count(tmp_path: Path) -> None:
    kw = {"episodes": 3, "seed": 1, "subtasks_per_episode": 2, "episodes_per_shard": 2, "progress": False}
    one = generate_ogbench(tmp_path / "w1", workers=1, **kw)
    two = generate_ogbench(tmp_path / "w2", workers=2, **kw)
    assert one["shards"] == two["shards"] and one["stats"] == two["stats"]
    for s in one["shards"]:
        assert (tmp_path / "w1" / s["path"]).read_bytes() == (tmp_path / "w2" / s["path"]).read_bytes()


# ---------------------------------------------------------------- cameras
CAM_SIZE = 32


@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory) -> Path:
    """The first subtask of the `dataset` fixture's 2 episodes, with the front camera (png, lossless)."""
    from data_tools.cli import main

    out = tmp_path_factory.mktemp("og_cam") / "scene_front"
    args = "generate ogbench --episodes 2 --workers 1 --seed 0 --subtasks-per-episode 1 --episodes-per-shard 1"
    main([*args.split(), "--out", str(out), "--cameras", "front", "--image-size", str(CAM_SIZE),
          "--codec", "png", "--no-progress"])
    return out


@pytest.mark.slow
def test_camera_frames_round_trip(camera_dataset: Path, dataset: Path) -> None:
    from dit_policy.data.codecs import decode_frames

    manifest = load_manifest(camera_dataset)
    assert manifest["embodiment"]["cameras"] == [
        {"name": "front", "height": CAM_SIZE, "width": CAM_SIZE, "codec": "png", "file": "front.pngs"}
    ]
    assert {k: v for k, v in manifest["embodiment"].items() if k != "cameras"} == {
        k: v for k, v in og.EMBODIMENT.items() if k != "cameras"
    }
    assert manifest["provenance"]["render"]["mujoco_gl"] and manifest["provenance"]["render"]["rotated_180"] == []
    state_only = {s["__key__"]: s for s in wds.WebDataset(shard_paths(dataset), shardshuffle=False).decode()}
    samples = list(wds.WebDataset(shard_paths(camera_dataset), shardshuffle=False))
    assert len(samples) == 2
    for s in samples:
        state = np.load(io.BytesIO(s["state.npy"]))
        frames = decode_frames(s["front.pngs"])  # (T, h, w, 3)
        assert frames.dtype == np.uint8 and frames.shape == (len(state), CAM_SIZE, CAM_SIZE, 3)
        assert frames.std() > 10 and not np.array_equal(frames[0], frames[-1])  # a scene, and the arm moves
        # rendering draws no random numbers: the states are the first subtask of the state-only episode
        np.testing.assert_array_equal(state, state_only[s["__key__"]]["state.npy"][: len(state)])


@pytest.mark.slow
def test_camera_dataset_streams_images(camera_dataset: Path) -> None:
    from dit_policy.data.mixture import build_stream, embodiments_and_normalizers

    manifest = load_manifest(camera_dataset)
    _, norms = embodiments_and_normalizers([manifest], "mean_std", "min_max")
    stream = build_stream([str(camera_dataset)], [manifest], [1.0], "weights", norms, [og.EMBODIMENT["name"]],
                          2, 4, 16, 1, seed=0, resample=False, cameras=["front"])
    batch = next(iter(stream))
    assert batch["obs"]["images"]["front"].shape == (16, 2, 3, CAM_SIZE, CAM_SIZE)
    assert batch["obs"]["image_mask"]["front"].all()


def test_camera_arguments_are_checked(tmp_path: Path) -> None:
    from data_tools.cli import main

    with pytest.raises(SystemExit, match="dit-data: error: cameras must be distinct OGBench scene cameras"):
        main(["generate", "ogbench", "--episodes", "1", "--out", str(tmp_path / "a"), "--cameras", "corner2"])
    with pytest.raises(ValueError, match="image_size"):
        generate_ogbench(tmp_path / "b", episodes=1, cameras=["front"], image_size=4)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_renderer_sees_the_scene_upright(env) -> None:
    """The front camera is neither upside down nor mirrored: moving the cube to world +y moves it right in the
    image, moving it towards the camera (+x) moves it down."""
    og.reset(env, og.episode_seed("eval", 0, 0))
    renderer = og.make_renderer(env, ["front"], 64)

    def frame(x: float, y: float, z: float = 0.02) -> np.ndarray:
        og.set_scene(env, cube_xyz=(x, y, z))
        return renderer.render()["front"].astype(float)

    try:
        hidden = frame(0.40, 0.06, -1.0)  # the cube under the floor: out of sight

        def cube_centre(x: float, y: float) -> np.ndarray:
            w = np.abs(frame(x, y) - hidden).sum(-1)  # (h, w) where the cube is
            rows, cols = np.indices(w.shape)
            return np.array([(rows * w).sum(), (cols * w).sum()]) / w.sum()  # (row, column) of the cube

        right, left = cube_centre(0.40, 0.15), cube_centre(0.40, -0.03)
        near, far = cube_centre(0.48, 0.15), cube_centre(0.30, 0.15)
    finally:
        renderer.close()
    assert right[1] > left[1] + 5 and near[0] > far[0] + 5, (right, left, near, far)


@pytest.mark.slow
def test_camera_generation_is_independent_of_worker_count(tmp_path: Path) -> None:
    kw = {"episodes": 5, "seed": 2, "subtasks_per_episode": 1, "episodes_per_shard": 2, "progress": False,
          "cameras": ["front"], "image_size": 32}  # 5 episodes: 2 chunks, so 2 workers really run
    one = generate_ogbench(tmp_path / "w1", workers=1, **kw)
    two = generate_ogbench(tmp_path / "w2", workers=2, **kw)
    assert one["shards"] == two["shards"]
    for s in one["shards"]:
        assert (tmp_path / "w1" / s["path"]).read_bytes() == (tmp_path / "w2" / s["path"]).read_bytes()
