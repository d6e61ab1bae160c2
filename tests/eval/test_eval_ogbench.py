"""Tests of the ogbench-scene suite: OGBench env backend of the runner, oracle policy, chains, report, CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

pytest.importorskip("ogbench")

from dit_policy.eval import cli  # noqa: E402
from dit_policy.eval.expert import ExpertPolicy  # noqa: E402
from dit_policy.eval.suites import available_suites, resolve_tasks  # noqa: E402
from dit_policy.eval.suites.ogbench_scene import SUITE, OGBenchOraclePolicy, evaluate_ogbench  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")  # not at import: that would change the whole session
SUBTASKS = ["open_drawer", "lock_window"]


@pytest.fixture(scope="module")
def oracle_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("eval_ogbench")
    report = evaluate_ogbench(
        OGBenchOraclePolicy(),
        tasks=SUBTASKS,
        chain_tasks=[1],
        episodes_per_task=2,
        workers=2,
        out_dir=out,
        progress=False,
    )
    return report, out


@pytest.mark.slow
def test_oracle_subtasks_and_report(oracle_report: tuple[dict[str, Any], Path]) -> None:
    report, out = oracle_report
    for key in (
        "suite",
        "mean_success",
        "ci95",
        "per_task",
        "episodes_per_task",
        "seed",
        "heldout",
        "chains",
    ):
        assert key in report
    assert report["suite"] == "ogbench-scene" and report["tasks"] == SUBTASKS
    assert set(report["per_task"]) == set(SUBTASKS) and report["mean_success"] >= 0.75
    assert report["heldout"]["mean_success"] >= 0.75
    assert report["num_episodes"] == 4 and report["max_steps"] == 200
    seeds = {r["seed"] for r in report["episodes"] if r["eval"] == "main"}
    assert len(seeds) == 4 and min(seeds) >= 1_000_000_000  # eval seed range, disjoint from training
    assert json.loads((out / "report.json").read_text())["suite"] == "ogbench-scene"
    assert (out / "success.png").stat().st_size > 1000
    assert "| open_drawer |" in (out / "report.md").read_text()


@pytest.mark.slow
def test_oracle_chains(oracle_report: tuple[dict[str, Any], Path]) -> None:
    chains = oracle_report[0]["chains"]
    assert set(chains["per_task"]) == {"task1"}
    task1 = chains["per_task"]["task1"]
    assert task1["subtasks"] == ["open_drawer", "open_window"]
    assert task1["avg_len"] == 2.0 and task1["success"] == 1.0
    for name, c in chains["per_task"].items():
        assert all(0 <= n <= len(c["subtasks"]) for n in c["completed"]), name


@pytest.mark.slow
def test_one_env_reused_across_subtasks_and_chains_gives_the_same_report(
    oracle_report: tuple[dict[str, Any], Path],
) -> None:
    """One episode at a time on one worker: its single scene env is re-aimed from subtask to subtask to chain
    (env_kind / retarget), and every outcome equals the all-at-once, two-worker run's."""
    report, _ = oracle_report
    again = evaluate_ogbench(OGBenchOraclePolicy(), tasks=SUBTASKS, chain_tasks=[1], episodes_per_task=2, workers=1,
                             max_concurrent=1, progress=False)
    assert again["per_task"] == report["per_task"]
    assert again["heldout"]["per_task"] == report["heldout"]["per_task"]
    assert again["chains"]["per_task"]["task1"]["completed"] == report["chains"]["per_task"]["task1"]["completed"]


def test_policy_without_the_embodiment_is_refused() -> None:
    with pytest.raises(ValueError, match="ur5e_ogbench_scene"):
        evaluate_ogbench(ExpertPolicy(), tasks=["open_drawer"], episodes_per_task=1, progress=False)


@pytest.mark.slow
def test_embodiment_is_selected_and_restored() -> None:
    class TwoRobots(OGBenchOraclePolicy):
        def __init__(self) -> None:
            super().__init__()
            self.embodiment_names = ["sawyer_metaworld", "ur5e_ogbench_scene"]
            self.active = "sawyer_metaworld"
            self.seen: list[str] = []

        def predict_action_chunk(self, obs, instruction, embodiment=None):
            self.seen.append(self.active)
            return super().predict_action_chunk(obs, instruction, embodiment="ur5e_ogbench_scene")

    policy = TwoRobots()
    report = evaluate_ogbench(
        policy,
        tasks=["lock_window"],
        episodes_per_task=1,
        workers=1,
        heldout=False,
        chains=False,
        progress=False,
    )
    assert report["per_task"] == {"lock_window": 1.0} and report["chains"] is None
    assert set(policy.seen) == {"ur5e_ogbench_scene"} and policy.active == "sawyer_metaworld"


@pytest.mark.slow
def test_a_policy_of_the_relative_layout_gets_relative_states() -> None:
    """A policy of "ur5e_ogbench_scene_relative" alone is stepped with 51-d states (the oracle reads the first 40),
    and the report names that embodiment; the oracle, serving both layouts, is evaluated on OGBench's 40-d one."""
    from dit_policy.envs import ogbench_env as og

    relative = og.embodiment("relative")["name"]

    class RelativeOracle(OGBenchOraclePolicy):
        def __init__(self) -> None:
            super().__init__()
            self.embodiment_names, self.active = [relative], relative
            self.dims: set[int] = set()

        def predict_action_chunk(self, obs, instruction, embodiment=None):
            self.dims.add(int(obs["state"].shape[-1]))
            return super().predict_action_chunk(obs, instruction, embodiment)

    policy = RelativeOracle()
    report = evaluate_ogbench(policy, tasks=["lock_window"], episodes_per_task=1, workers=1, heldout=False,
                              chains=False, progress=False)
    assert policy.dims == {len(og.embodiment("relative")["state_names"])} == {51}
    assert report["embodiment"] == relative and report["per_task"] == {"lock_window": 1.0}
    assert SUITE.policy_embodiment(OGBenchOraclePolicy())["name"] == "ur5e_ogbench_scene"


def test_suite_names_and_task_filter() -> None:
    assert "ogbench-scene" in available_suites()
    assert resolve_tasks("ogbench-scene", ["lock_window"]) == ("lock_window",)
    with pytest.raises(ValueError, match="unknown task"):
        resolve_tasks("ogbench-scene", ["reach-v3"])


@pytest.mark.slow
def test_cli_ogbench(capsys: pytest.CaptureFixture[str]) -> None:
    report = cli.run(
        [
            "--policy",
            "expert",
            "--suite",
            "ogbench-scene",
            "--tasks",
            "lock_window",
            "--episodes-per-task",
            "1",
            "--workers",
            "1",
            "--no-heldout",
            "--no-chains",
            "--no-progress",
        ]
    )
    assert report["suite"] == "ogbench-scene" and list(report["per_task"]) == ["lock_window"]
    assert report["chains"] is None
    assert "lock_window" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="unknown task"):
        cli.run(["--policy", "expert", "--suite", "ogbench-scene", "--tasks", "fly"])


def _stats(dim: int) -> dict[str, list[float]]:
    return {"mean": [0.0] * dim, "std": [1.0] * dim, "min": [-1.0] * dim, "max": [1.0] * dim,
            "q01": [-1.0] * dim, "q99": [1.0] * dim}


@pytest.mark.slow
def test_image_policy_sees_its_ur5e_cameras(tmp_path: Path) -> None:
    """A two-robot image policy (Sawyer: corner2, UR5e: front) gets rendered front frames on ogbench-scene."""
    from dit_policy.config import DiTConfig, PolicyConfig
    from dit_policy.data.normalize import Normalizer
    from dit_policy.envs import metaworld_env as mw
    from dit_policy.envs import ogbench_env as og
    from dit_policy.models.policy import Policy
    from dit_policy.models.vision import VisionConfig

    specs = [mw.EMBODIMENT, og.EMBODIMENT]
    norms = {e["name"]: Normalizer(e["name"], {"state": _stats(e["state_dim"]), "action": _stats(e["action_dim"])},
                                   "mean_std", "min_max") for e in specs}
    cfg = PolicyConfig(dit=DiTConfig(size="tiny"), obs_horizon=2, action_horizon=4, action_exec=2,
                       num_inference_steps=2,
                       vision=VisionConfig(model="test_resnet", cameras=["corner2", "front"], image_size=32))
    torch.manual_seed(0)
    cams = {mw.EMBODIMENT["name"]: ["corner2"], og.EMBODIMENT["name"]: ["front"]}
    policy = Policy(cfg, specs, norms, embodiment_cameras=cams)
    seen: list[dict[str, torch.Tensor]] = []
    predict = policy.predict_action_chunk

    def capture(obs: dict[str, Any], instruction: list[str], **kw: Any) -> torch.Tensor:
        seen.append({cam: torch.as_tensor(x).clone() for cam, x in obs["images"].items()})
        return predict(obs, instruction, **kw)

    policy.predict_action_chunk = capture  # type: ignore[method-assign]
    report = evaluate_ogbench(policy, tasks=["open_drawer"], chains=False, heldout=False, episodes_per_task=1,
                              workers=1, max_steps=4, progress=False)
    assert report["num_episodes"] == 1 and policy.active == mw.EMBODIMENT["name"]  # selection restored
    assert seen and all(set(s) == {"front"} for s in seen)
    frames = seen[-1]["front"]
    assert frames.dtype == torch.uint8 and frames.shape == (1, 2, 3, 32, 32) and frames.float().std() > 10
    policy.embodiment_cameras[og.EMBODIMENT["name"]] = ["corner2"]
    with pytest.raises(ValueError, match=r"UR5e camera\(s\) \['corner2'\] are not OGBench scene cameras"):
        evaluate_ogbench(policy, tasks=["open_drawer"], episodes_per_task=1, workers=1, progress=False)


def test_videos_record_the_first_episodes_of_each_subtask_and_chain(tmp_path: Path) -> None:
    report = evaluate_ogbench(OGBenchOraclePolicy(), tasks=["open_drawer"], chain_tasks=[1], episodes_per_task=2,
                              workers=1, heldout=False, videos=1, video_size=64, out_dir=tmp_path, progress=False)
    assert sorted(report["videos"]) == ["open_drawer", "task1"]
    for task, paths in report["videos"].items():
        assert len(paths) == 1 and (tmp_path / paths[0]).stat().st_size > 1000, (task, paths)
    assert "## Videos" in (tmp_path / "report.md").read_text()
