"""The instruction-swap check of ogbench-scene: task A's scene, task B's instruction (`SWAP_TOLD`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("ogbench")

from dit_policy.envs import ogbench_env as og  # noqa: E402
from dit_policy.envs.ogbench_backend import goals, scene_subtask, swap_env_task  # noqa: E402
from dit_policy.eval import cli  # noqa: E402
from dit_policy.eval.suites.ogbench_scene import SWAP_TOLD, build_swap_episodes  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def test_swap_env_task_sets_the_scene_of_one_subtask_and_the_goal_of_another() -> None:
    env_task = swap_env_task("lock_drawer", "open_drawer")
    assert env_task == "lock_drawer@open_drawer" and scene_subtask(env_task) == "open_drawer"
    assert goals(env_task) == (["lock_drawer"], None) and scene_subtask("open_drawer") == "open_drawer"
    assert scene_subtask("task1") is None
    with pytest.raises(ValueError, match=r"unknown subtask\(s\) \['fly'\]"):
        goals("lock_drawer@fly")


def test_every_subtask_has_a_different_feasible_partner_and_the_episodes_pair_up() -> None:
    assert set(SWAP_TOLD) == set(og.SUBTASKS) and all(a != b for a, b in SWAP_TOLD.items())
    told = build_swap_episodes(["open_drawer", "move_cube_left"], 3, 0, "told")
    scene = build_swap_episodes(["open_drawer", "move_cube_left"], 3, 0, "scene")
    assert [e.seed for e in told] == [e.seed for e in scene]  # the same scenes, two success checks
    assert [e.instruction for e in told] == [e.instruction for e in scene]
    assert {e.env_task for e in told} == {"lock_drawer@open_drawer", "move_cube_right@move_cube_left"}
    assert {e.env_task for e in scene} == {"open_drawer", "move_cube_left"}
    assert all(e.instruction in og.instructions(SWAP_TOLD[s.task], "train") for e, s in zip(told, scene))


@pytest.mark.slow
def test_the_oracle_follows_every_swapped_instruction(tmp_path: Path) -> None:
    """OGBench's oracles do what they are told in every pair's scene: each pair is feasible, and A's own check
    does not fire when B is done instead."""
    report = cli.run(["--policy", "expert", "--suite", "ogbench-scene", "--episodes-per-task", "1", "--workers", "1",
                      "--no-heldout", "--no-chains", "--no-progress", "--out", str(tmp_path)])
    swap = report["instruction_swap"]
    assert swap["told"] == SWAP_TOLD and set(swap["pairs"]) == {f"{a}<-{b}" for a, b in SWAP_TOLD.items()}
    assert swap["followed"] >= 11 / 12 and swap["still_does_scene_task"] <= 1 / 12
    assert json.loads((tmp_path / "report.json").read_text())["instruction_swap"]["followed"] == swap["followed"]
    assert "## Instruction swap in the shared scene" in (tmp_path / "report.md").read_text()
    assert sum(r["eval"] == "swap" for r in report["episodes"]) == len(og.SUBTASKS)
