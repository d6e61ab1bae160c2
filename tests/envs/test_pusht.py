"""The PushT suite: geometry against gym-pusht's simulator, seeds, routes, the push-planner expert, the demo
generator and the suite's report (needs the pusht extra)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_pusht")

from dit_policy.envs import pusht_env as pe  # noqa: E402
from dit_policy.envs import pusht_expert as px  # noqa: E402

REPO_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _wander(env, seed: int, steps: int, layout: str):
    """Reset to `seed`, then drive the agent through the T's neighbourhood for `steps` steps."""
    rng = np.random.default_rng(seed)
    state = pe.reset(env, seed, layout)
    out = []
    for _ in range(steps):
        target = pe.env_pose(env)[:2] + rng.uniform(-60, 60, 2)
        state, ok, cov = pe.step(env, target, layout)
        out.append((state, cov, pe.env_pose(env).copy()))
    return out


def test_geometry_matches_the_simulator():
    env = pe.make_env()
    for seed in range(3):
        for state, cov, pose in _wander(env, seed, 15, "keypoints")[::5]:
            assert pe.coverage(pose) == pytest.approx(cov, abs=1e-9)
            assert np.abs(pe.keypoints(pose) - state[2:].reshape(8, 2)).max() < 1e-3
            fitted = pe.pose_from_keypoints(state[2:].reshape(8, 2))
            assert np.abs(fitted[:2] - pose[:2]).max() < 1e-3
            assert abs((fitted[2] - pose[2] + math.pi) % (2 * math.pi) - math.pi) < 1e-4
    assert pe.coverage(pe.GOAL_POSE) == pytest.approx(1.0)
    assert pe.coverage(pe.GOAL_POSE + np.array([200.0, 0, 0])) == pytest.approx(0.0)


def test_both_layouts_describe_the_same_scene():
    env = pe.make_env()
    a = pe.reset(env, 7, "pose")
    b = pe.reset(env, 7, "keypoints")
    assert a.shape == (5,) and b.shape == (18,)
    agent_a, pose_a = pe.poses(a[None])
    agent_b, pose_b = pe.poses(b[None])
    np.testing.assert_allclose(agent_a, agent_b)
    np.testing.assert_allclose(pose_a, pose_b, atol=1e-3)
    assert pe.embodiment("pose")["name"] == "pusht"  # what `dit-data convert zarr` names Diffusion Policy's data
    assert pe.layout_of(pe.embodiment("keypoints")["name"]) == "keypoints"
    with pytest.raises(ValueError, match="state layout"):
        pe.embodiment("scene")
    with pytest.raises(ValueError, match="5-D .* or 18-D"):
        pe.poses(np.zeros((1, 7)))


def test_demo_and_eval_seeds_are_disjoint():
    demo = [pe.episode_seed("train", s, i) for s in (0, 99) for i in (0, pe.TRAIN_SEEDS_PER_SLOT - 1)]
    evals = [pe.episode_seed("eval", s, i) for s in (0, 99) for i in (0, pe.TRAIN_SEEDS_PER_SLOT - 1)]
    assert max(demo) < pe.EVAL_SEED_BASE <= min(evals)
    with pytest.raises(ValueError):
        pe.episode_seed("eval", 100, 0)


def test_route_is_the_side_of_the_first_contact():
    pose = np.array([256.0, 256.0, 0.3])
    def touching(local_point, normal):
        """A 2-state trajectory: far away, then touching the T at `local_point` (block frame) from outside."""
        p = pe.rotate(0.3, np.asarray(local_point, float) + np.asarray(normal, float) * (pe.AGENT_RADIUS + 1))
        far = np.concatenate([[20.0, 20.0], pose])
        return np.stack([far, np.concatenate([p + pose[:2], pose])]).astype(np.float32)

    assert pe.classify_route(touching((-40, 0), (0, -1))) == "left"  # under the bar's left half
    assert pe.classify_route(touching((15, 80), (1, 0))) == "right"  # beside the stem's right side
    assert pe.classify_route(touching((-60, 15), (-1, 0))) == "left"
    assert pe.classify_route(touching((0, 400), (0, 1))[:1]) == "none"
    assert pe.route_entropy(["left", "right"]) == pytest.approx(1.0)
    assert pe.route_entropy(["left"] * 4) == pytest.approx(0.0)


def test_a_planned_push_moves_the_block_as_the_simulator_does():
    """The planner's private physics is gym-pusht's: the same push from the same state ends in the same pose."""
    env = pe.make_env()
    pe.reset(env, 3)
    pose = pe.env_pose(env)
    start = pe.rotate(pose[2], np.array([0.0, -px.STANDOFF])) + pose[:2]  # under the bar's middle
    direction = pe.rotate(pose[2], np.array([0.0, 1.0]))
    predicted = px.PushSim().push(pose, start, direction, 30.0)
    env.agent.position, env.agent.velocity = tuple(start), (0.0, 0.0)
    for target in px.push_targets(start, direction, 30.0):
        pe.step(env, target)
    moved = pe.env_pose(env)
    assert np.linalg.norm(moved[:2] - pose[:2]) > 10  # it did push the block
    assert np.abs(moved[:2] - predicted[:2]).max() < 1.0
    assert abs((moved[2] - predicted[2] + math.pi) % (2 * math.pi) - math.pi) < 0.02


def test_the_expert_solves_pusht():
    env = pe.make_env()
    results = [px.rollout(env, pe.episode_seed("train", 0, i)) for i in range(3)]
    assert sum(r["success_step"] is not None for r in results) >= 2
    for r in results:
        assert r["state"].shape == (len(r["action"]), 18) and r["action"].shape[1] == 2
        if r["success_step"] is not None:
            assert r["max_coverage"] > pe.SUCCESS_COVERAGE
            assert len(r["state"]) == r["success_step"] + 1  # no extra steps by default


def test_generator_writes_demos_with_routes(tmp_path):
    from data_tools.pusht_gen import generate_pusht

    manifest = generate_pusht(tmp_path / "d", episodes=3, workers=1, state="pose", extra_steps=2, progress=False)
    assert manifest["num_episodes"] == 3
    assert manifest["embodiment"]["name"] == "pusht" and manifest["embodiment"]["state_dim"] == 5
    prov = manifest["provenance"]
    assert sum(prov["routes"].values()) == 3 and prov["routes"]["none"] == 0
    assert 0.0 <= prov["route_entropy"] <= 1.0
    from data_tools.shards import read_dataset

    _, episodes = read_dataset(tmp_path / "d")
    metas = [ep["meta"] for ep in episodes.values()]
    assert all(ep["state"].shape[1] == 5 and ep["action"].shape[1] == 2 for ep in episodes.values())
    assert len(metas) == 3
    for meta in metas:
        assert meta["mode"] in pe.ROUTE_MODES and meta["max_coverage"] > pe.SUCCESS_COVERAGE
        assert meta["seed"] < pe.EVAL_SEED_BASE and meta["instruction"]


def test_suite_reports_coverage_and_routes_for_the_expert(tmp_path):
    from dit_policy.eval.suites import evaluate, get_suite

    suite = get_suite("pusht")
    report = evaluate(suite.expert(), "pusht", episodes_per_task=3, workers=1, heldout=False, progress=False,
                      out_dir=tmp_path)
    extra = report["pusht"]
    assert set(extra) == {"main", "routes"}
    assert 0.0 <= extra["main"]["avg_max_coverage"] <= 1.0
    assert extra["main"]["success"] == report["mean_success"]
    assert extra["routes"]["successes"] + extra["routes"]["failed"] == 3
    assert all(ep["route"] in pe.ROUTE_LABELS and "max_coverage" in ep for ep in report["episodes"])
    assert report["embodiment"] == "pusht_keypoints"
    assert all(s >= pe.EVAL_SEED_BASE for s in suite.eval_seeds("push_t", 3))
    assert (tmp_path / "report.json").exists()


class _PoseSpy:
    """A policy that serves only the 5-D layout, records the state widths it gets and stays where it is."""

    obs_horizon = 1
    action_horizon = 2
    action_exec = 2
    embodiment_names = ["pusht"]

    def __init__(self):
        self.widths = set()

    def predict_action_chunk(self, obs, instruction):

        s = obs["state"][:, -1]
        self.widths.add(int(s.shape[-1]))
        return s[:, None, :2].repeat(1, 2, 1)


def test_suite_evaluates_a_pose_policy_on_pose_states():
    from dit_policy.eval.suites import evaluate

    spy = _PoseSpy()
    report = evaluate(spy, "pusht", episodes_per_task=2, workers=1, heldout=False, progress=False, max_steps=5)
    assert spy.widths == {5}
    assert report["embodiment"] == "pusht" and report["mean_success"] == 0.0
    assert [ep["route"] for ep in report["episodes"]] == ["none", "none"]  # it never moved


def test_config_accepts_pusht_layouts_only():
    from dit_policy.config import GenerateConfig

    assert GenerateConfig(source="pusht", options={"state_layout": "pose"}).options["state_layout"] == "pose"
    with pytest.raises(ValueError, match="data.generate.options.state_layout"):
        GenerateConfig(source="pusht", options={"state_layout": "scene"})


def test_human_zarr_data_trains_and_evaluates_on_the_suite(tmp_path):
    """The human-data path: Diffusion Policy's ReplayBuffer layout (data/state 5-D, data/action, meta/episode_ends),
    here written from two expert demos, converted by `dit-data convert zarr`, trained with configs/pusht.yaml
    (generation off), evaluated on the suite: the policy serves "pusht", so it gets 5-D pose states."""
    import zarr

    from data_tools.cli import main as dit_data
    from dit_policy.config import load_config
    from dit_policy.eval.suites import evaluate
    from dit_policy.models.policy import Policy
    from dit_policy.training.checkpoint import latest_checkpoint
    from dit_policy.training.loop import train

    env = pe.make_env()
    demos = [px.rollout(env, pe.episode_seed("train", 1, i), layout="pose") for i in range(2)]
    src = tmp_path / "pusht_cchi_v7_replay.zarr"
    root = zarr.open_group(str(src), mode="w")
    data, meta = root.create_group("data"), root.create_group("meta")
    for key in ("state", "action"):
        value = np.concatenate([d[key] for d in demos]).astype(np.float32)
        data.create_array(key, shape=value.shape, dtype=value.dtype)[...] = value
    ends = np.cumsum([len(d["state"]) for d in demos]).astype(np.int64)
    meta.create_array("episode_ends", shape=ends.shape, dtype=ends.dtype)[...] = ends
    out = tmp_path / "pusht_human"
    assert dit_data(["convert", "zarr", str(src), "--out", str(out), "--no-progress",
                     "--instruction", "push the T into place"]) == 0
    cfg = load_config(REPO_CONFIGS / "pusht.yaml", [
        f"data.root={out}", "data.generate.enabled=false", f"run_root={tmp_path / 'runs'}", "name=human",
        "logger=none", "eval.after_train=false", "train.steps=2", "train.batch_size=8", "train.ckpt_every=2",
        "train.threads=1", "policy.dit.size=tiny", "data.num_workers=0", "data.shuffle_buffer=100"])
    train(cfg)
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert policy.embodiment_names == ["pusht"]
    report = evaluate(policy, "pusht", episodes_per_task=1, workers=1, heldout=False, progress=False, max_steps=3)
    assert report["embodiment"] == "pusht" and report["num_episodes"] == 1
    assert 0.0 <= report["pusht"]["main"]["avg_max_coverage"] <= 1.0
