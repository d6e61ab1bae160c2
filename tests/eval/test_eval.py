"""Tests of dit_policy.eval: runner (receding horizon, workers), suites, report files, expert oracle, CLI."""

from __future__ import annotations

import json
import multiprocessing as mp
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dit_policy.envs.metaworld_env import INSTRUCTIONS, MetaWorldBackend
from dit_policy.eval import cli
from dit_policy.eval.expert import ExpertPolicy
from dit_policy.eval.runner import EnvPool, EnvWorkerError, Episode, noise_seed, run_episodes, takes_generator
from dit_policy.eval.suites import evaluate, format_table, resolve_tasks, wilson_interval
from dit_policy.eval.suites.metaworld import build_episodes

TASKS = ["reach-v3", "drawer-close-v3"]


@pytest.fixture(scope="module")
def expert_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("eval_expert")
    report = evaluate(
        ExpertPolicy(), tasks=TASKS, episodes_per_task=1, workers=2, out_dir=out, progress=False
    )
    return report, out


@pytest.fixture(scope="module")
def pool() -> Any:
    with EnvPool(workers=2, backend=MetaWorldBackend()) as p:
        yield p


def test_harness_with_expert(expert_report: tuple[dict[str, Any], Path]) -> None:
    report, out = expert_report
    for key in ("suite", "mean_success", "ci95", "per_task", "episodes_per_task", "checkpoint", "seed"):
        assert key in report
    assert report["per_task"] == {"reach-v3": 1.0, "drawer-close-v3": 1.0}
    assert report["mean_success"] == 1.0
    lo, hi = report["ci95"]
    assert 0.0 < lo < 1.0 and hi == 1.0
    assert report["heldout"]["per_task"] == {"reach-v3": 1.0, "drawer-close-v3": 1.0}
    assert set(report["wall_s"]) == {"main", "heldout", "swap", "total"}
    heldout_texts = {r["instruction"] for r in report["episodes"] if r["eval"] == "heldout"}
    assert heldout_texts <= {t for task in TASKS for t in INSTRUCTIONS[task][1]}
    assert json.loads((out / "report.json").read_text())["per_task"] == report["per_task"]
    assert (out / "success.png").stat().st_size > 1000
    md = (out / "report.md").read_text()
    assert "| task | success | held-out | swap-still-does-A |" in md and "| reach-v3 |" in md
    table = format_table(report)
    assert "drawer-close-v3" in table and "mean" in table


def test_instruction_swap_with_expert(expert_report: tuple[dict[str, Any], Path]) -> None:
    report, _ = expert_report
    swap = report["instruction_swap"]
    assert set(swap["pairs"]) == {"reach-v3<-drawer-close-v3", "drawer-close-v3<-reach-v3"}
    # The expert follows the instruction: closing a drawer in the reach scene never reaches its goal.
    # (Reaching the drawer-close goal does shut the drawer, so that pair is done "anyway".)
    assert swap["pairs"]["reach-v3<-drawer-close-v3"] == 0.0
    assert swap["still_does_scene_task"] < report["mean_success"]
    swapped = [r for r in report["episodes"] if r["eval"] == "swap"]
    assert all(r["task"] != r["env_task"] for r in swapped)
    assert {r["instruction"] for r in swapped if r["env_task"] == "reach-v3"} <= set(
        INSTRUCTIONS["drawer-close-v3"][0]
    )


class RecordingPolicy:
    """Returns chunks whose executed part holds still and whose tail moves up: executing past Ta shows."""

    obs_horizon = 3
    action_horizon = 4
    action_exec = 2

    def __init__(self) -> None:
        self.calls: list[tuple[torch.Tensor, list[str]]] = []

    def predict_action_chunk(self, obs: dict[str, torch.Tensor], instruction: list[str]) -> torch.Tensor:
        state = obs["state"]
        assert torch.is_inference_mode_enabled()
        self.calls.append((state.clone(), list(instruction)))
        chunk = torch.zeros(state.shape[0], self.action_horizon, 4)  # (B, H, A)
        chunk[:, self.action_exec :, 2] = 1.0  # never executed: would lift the hand
        return chunk


def test_receding_horizon(pool: EnvPool) -> None:
    policy = RecordingPolicy()
    episodes = [Episode("drawer-open-v3", 1_000_000 + i, "open the drawer") for i in range(2)]
    results = run_episodes(policy, episodes, pool=pool, max_steps=10)
    assert [r.steps for r in results] == [10, 10] and not any(r.success for r in results)
    assert len(policy.calls) == 5  # ceil(10 / Ta)
    states = [s for s, _ in policy.calls]
    assert all(s.shape == (2, 3, 39) and s.dtype == torch.float32 for s in states)
    first = states[0]
    assert torch.equal(first[:, 0], first[:, 1]) and torch.equal(first[:, 1], first[:, 2])  # padded start
    assert not torch.equal(first[0, 0], first[1, 0])  # the two seeds give different scenes
    for prev, cur in zip(states, states[1:]):  # history advances by Ta steps, oldest first
        assert torch.equal(cur[:, 0], prev[:, -1])
    assert torch.equal(states[1][:, 0], first[:, 0])  # [s0, s1, s2]: s0 is the reset state
    hand_z = torch.stack([s[:, -1, 2] for s in states])  # (calls, B)
    assert (hand_z - hand_z[0]).abs().max() < 5e-3  # only the held actions ran, not the lifting tail
    assert policy.calls[0][1] == ["open the drawer", "open the drawer"]


class NoisyPolicy(RecordingPolicy):
    """Records, per instruction, the draws it makes from the per-episode generators the runner passes."""

    def __init__(self) -> None:
        super().__init__()
        self.draws: dict[str, list[float]] = {}

    def predict_action_chunk(self, obs, instruction, generator=None):
        assert generator is not None and len(generator) == len(instruction)
        for text, g in zip(instruction, generator):
            self.draws.setdefault(text, []).append(torch.randn((), generator=g).item())
        return super().predict_action_chunk(obs, instruction)


def test_sampling_noise_is_per_episode_whatever_the_batch_order_or_waves(pool: EnvPool) -> None:
    episodes = [Episode("drawer-open-v3", 1_000_000 + i, f"open the drawer {i}") for i in range(3)]
    together, alone, reversed_waves = NoisyPolicy(), NoisyPolicy(), NoisyPolicy()
    run_episodes(together, episodes, pool=pool, max_steps=6)
    run_episodes(alone, episodes[1:2], pool=pool, max_steps=6)
    run_episodes(reversed_waves, episodes[::-1], pool=pool, max_steps=6, max_concurrent=1)
    assert len(together.draws["open the drawer 1"]) == 3  # ceil(6 / Ta) chunks
    assert alone.draws["open the drawer 1"] == together.draws["open the drawer 1"]
    assert reversed_waves.draws == together.draws
    assert len({d[0] for d in together.draws.values()}) == 3  # distinct episodes, distinct noise
    assert noise_seed(episodes[0]) != noise_seed(Episode("reach-v3", episodes[0].seed, "x"))
    assert not takes_generator(ExpertPolicy()) and takes_generator(together)


def test_waves_and_expert_shapes(pool: EnvPool) -> None:
    policy = RecordingPolicy()
    episodes = [Episode("drawer-open-v3", 1_000_000 + i, "open the drawer") for i in range(3)]
    results = run_episodes(policy, episodes, pool=pool, max_steps=4, max_concurrent=2)
    assert [r.seed for r in results] == [e.seed for e in episodes]
    assert [s.shape[0] for s, _ in policy.calls] == [2, 2, 1, 1]
    expert = ExpertPolicy()
    out = expert.predict_action_chunk(
        {"state": torch.zeros(2, 1, 39)}, ["close the drawer", "shut the drawer"]
    )
    assert out.shape == (2, 1, 4)
    with pytest.raises(ValueError, match="does not know"):
        expert.predict_action_chunk({"state": torch.zeros(1, 1, 39)}, ["dance"])


def test_worker_error_is_raised_not_hung() -> None:
    before = set(mp.active_children())
    with pytest.raises(EnvWorkerError, match="unknown MetaWorld task 'nope-v3'"):
        run_episodes(ExpertPolicy(), [Episode("reach-v3", 0, "reach the red goal", "nope-v3")], workers=1,
                     max_steps=200, backend=MetaWorldBackend())
    assert set(mp.active_children()) <= before  # the worker was joined


def test_policy_error_closes_workers() -> None:
    class Broken(RecordingPolicy):
        def predict_action_chunk(self, obs: dict[str, torch.Tensor], instruction: list[str]) -> torch.Tensor:
            return torch.zeros(1, 1, 4)  # wrong H (< Ta)

    before = set(mp.active_children())
    with pytest.raises(ValueError, match="must return"):
        run_episodes(Broken(), [Episode("reach-v3", 0, "reach the red goal")], workers=1, max_steps=200,
                     backend=MetaWorldBackend())
    assert set(mp.active_children()) <= before


def test_suite_helpers() -> None:
    assert len(resolve_tasks("metaworld-mt10")) == 10
    with pytest.raises(ValueError, match="unknown suite"):
        resolve_tasks("metaworld-mt11")
    with pytest.raises(ValueError, match="fly-v3"):
        resolve_tasks("metaworld-mt10", ["reach-v3", "fly-v3"])
    main, swap = build_episodes(TASKS, 4, 0, "main"), build_episodes(TASKS, 4, 0, "swap")
    assert [e.seed for e in main] == [e.seed for e in swap] and len({e.seed for e in main}) == 8
    assert [e.instruction for e in main[:4]] == [*INSTRUCTIONS["reach-v3"][0], INSTRUCTIONS["reach-v3"][0][0]]
    assert all(e.env_task == "reach-v3" and e.task == "drawer-close-v3" for e in swap[:4])
    lo, hi = wilson_interval(97, 100)
    assert lo < 0.97 < hi and abs(lo - 0.915) < 1e-3
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_cli_missing_checkpoint_one_line_error() -> None:
    cmd = [
        sys.executable,
        "-m",
        "dit_policy.eval.cli",
        "--checkpoint",
        "/nonexistent",
        "--episodes-per-task",
        "1",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert proc.stderr.strip().count("\n") == 0 and "/nonexistent" in proc.stderr
    assert proc.stderr.startswith("dit-eval: error:") and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--policy", "expert", "--suite", "libero-100"], "unknown suite 'libero-100'"),
        (["--policy", "expert", "--tasks", "reach-v3,fly-v3"], "fly-v3"),
        (["--suite", "metaworld-mt10"], "--checkpoint"),
        (["--policy", "expert", "--seed", "200"], "--seed"),
        (["--policy", "expert", "--action-exec", "2"], "--action-exec needs a checkpoint"),
        (["--policy", "expert", "--action-exec", "0"], "--action-exec must be >= 1"),
        (["--policy", "expert", "--guidance-scale", "2"], "--guidance-scale needs a checkpoint"),
    ],
)
def test_cli_bad_input(argv: list[str], match: str) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    msg = str(exc.value.code)
    assert msg.startswith("dit-eval: error:") and match in msg and "\n" not in msg


def test_cli_expert_writes_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--policy", "expert", "--tasks", "reach-v3", "--episodes-per-task", "1", "--workers", "1"]
    report = cli.run([*argv, "--no-heldout", "--no-swap", "--no-progress", "--out", str(tmp_path)])
    assert report["per_task"] == {"reach-v3": 1.0} and report["heldout"] is None
    assert report["instruction_swap"] is None
    assert "reach-v3" in capsys.readouterr().out
    assert json.loads((tmp_path / "report.json").read_text())["checkpoint"] == "expert"
    assert np.isclose(report["mean_success"], 1.0)


def test_metaworld_suite_selects_the_sawyer_on_a_multi_robot_policy() -> None:
    class TwoRobots(ExpertPolicy):
        def __init__(self) -> None:
            super().__init__()
            self.embodiment_names = ["ur5e_ogbench_scene", "sawyer_metaworld"]
            self.active = "ur5e_ogbench_scene"  # the last robot used, as after an ogbench-scene evaluation
            self.seen: list[str] = []

        def select_embodiment(self, name: str) -> None:
            self.active = name

        def predict_action_chunk(self, obs, instruction):
            self.seen.append(self.active)
            return super().predict_action_chunk(obs, instruction)

    policy = TwoRobots()
    report = evaluate(policy, tasks=["reach-v3"], episodes_per_task=1, workers=1, heldout=False, swap=False,
                      progress=False)
    assert report["per_task"] == {"reach-v3": 1.0}
    assert set(policy.seen) == {"sawyer_metaworld"} and policy.active == "ur5e_ogbench_scene"
    policy.embodiment_names = ["ur5e_ogbench_scene"]
    with pytest.raises(ValueError, match="does not serve the embodiment 'sawyer_metaworld'"):
        evaluate(policy, tasks=["reach-v3"], episodes_per_task=1, workers=1, progress=False)
