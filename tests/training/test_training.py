"""The training loop end to end on the debug config: checkpoints, exact resume, 2-process DDP, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dit_policy.config import load_config
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import TrainingError, train
from tests.conftest import DEBUG_TASKS, REPO

DEBUG = REPO / "configs" / "debug.yaml"


def _run(args: list[str], **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    return subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=600, **kw)


def _weights(ckpt) -> dict:
    return load_file(str(ckpt / "train_state" / "model.safetensors")) | {
        f"ema.{k}": v for k, v in load_file(str(ckpt / "model.safetensors")).items()}


def test_debug_trains_and_writes_a_run_dir(debug_overrides, tmp_path):
    cfg = load_config(DEBUG, debug_overrides + ["name=plain"])
    summary = train(cfg)
    run = tmp_path / "runs" / "plain"
    assert (run / "config.yaml").read_text().startswith("name: plain")
    assert summary["end_step"] == 4 and summary["num_processes"] == 1
    last = latest_checkpoint(run)
    assert last.name == "step_4" and (run / "checkpoints" / "last").resolve() == last
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last", "step_2", "step_4"]
    for name in ("model.safetensors", "config.yaml", "normalization.json", "trainer.json"):
        assert (last / name).is_file()
    assert not list((run / "checkpoints").glob(".tmp*"))
    policy = Policy.from_pretrained(last)
    chunk = policy.predict_action_chunk({"state": torch.zeros(2, 2, 39)}, ["close the drawer"] * 2)
    assert chunk.shape == (2, 8, 4) and torch.isfinite(chunk).all()


def test_resume_matches_an_uninterrupted_run(debug_overrides):
    train(load_config(DEBUG, debug_overrides + ["name=full"]))
    train(load_config(DEBUG, debug_overrides + ["name=cut", "train.stop_at=2"]))
    cut = load_config(DEBUG, debug_overrides + ["name=cut", "resume=true"])
    summary = train(cut)
    assert summary["start_step"] == 2 and summary["end_step"] == 4
    full_w, cut_w = _weights(cut.run_dir.parent / "full" / "checkpoints" / "step_4"), _weights(
        cut.run_dir / "checkpoints" / "step_4")
    assert full_w.keys() == cut_w.keys()
    for k in full_w:
        # exact: the same ops on the same batches in the same order
        torch.testing.assert_close(cut_w[k], full_w[k], rtol=0, atol=0, msg=k)
    # and resuming really restored something: the step-2 weights differ from the step-4 weights
    step2 = _weights(cut.run_dir / "checkpoints" / "step_2")
    assert any(not torch.equal(step2[k], cut_w[k]) for k in step2)


def test_refuses_to_overwrite_a_run_with_checkpoints(debug_overrides):
    cfg = load_config(DEBUG, debug_overrides + ["name=keep"])
    train(cfg)
    before = (cfg.run_dir / "checkpoints" / "step_4" / "model.safetensors").read_bytes()
    with pytest.raises(TrainingError, match="resume=true"):
        train(load_config(DEBUG, debug_overrides + ["name=keep"]))
    assert (cfg.run_dir / "checkpoints" / "step_4" / "model.safetensors").read_bytes() == before


def test_non_finite_loss_stops_with_the_step(debug_overrides, monkeypatch):
    real_forward = Policy.forward

    def nan_after_one(self, batch):
        loss, metrics = real_forward(self, batch)
        nan_after_one.calls += 1
        return (loss * float("nan") if nan_after_one.calls > 1 else loss), metrics

    nan_after_one.calls = 0
    monkeypatch.setattr(Policy, "forward", nan_after_one)
    with pytest.raises(TrainingError, match="non-finite loss .* at step 1"):
        train(load_config(DEBUG, debug_overrides + ["name=nan"]))


LAUNCH_2 = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", "launch/cpu_2proc.yaml"]


def _rank_weights(run_dir) -> list[dict]:
    """Each rank's final weights, written by tests/ddp_probe.py after train() returned."""
    return [load_file(str(run_dir / "rank_weights" / f"rank{r}.safetensors")) for r in (0, 1)]


def _assert_ranks_agree(run_dir, last_step: int, earlier_step: int) -> None:
    rank0, rank1 = _rank_weights(run_dir)
    assert rank0.keys() == rank1.keys()
    for k in rank0:  # DDP broadcasts rank 0's init and all-reduces the gradients: both ranks apply the same
        torch.testing.assert_close(rank1[k], rank0[k], rtol=0, atol=0, msg=k)  # update with the same ops
    saved = load_file(str(run_dir / "checkpoints" / f"step_{last_step}" / "train_state" / "model.safetensors"))
    earlier = load_file(str(run_dir / "checkpoints" / f"step_{earlier_step}" / "train_state" / "model.safetensors"))
    assert saved.keys() == rank0.keys() and all(torch.equal(saved[k], rank0[k]) for k in saved)
    assert any(not torch.equal(earlier[k], rank0[k]) for k in earlier)  # and the weights did train


@pytest.mark.slow
def test_two_process_ddp_launch(debug_overrides):
    proc = _run([*LAUNCH_2, "-m", "tests.ddp_probe", "train", "--config", str(DEBUG), *debug_overrides, "name=ddp"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = Path([o for o in debug_overrides if o.startswith("run_root=")][0].split("=", 1)[1]) / "ddp"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["num_processes"] == 2 and summary["end_step"] == 4
    ckpt = run / "checkpoints" / "step_4"
    assert (ckpt / "train_state" / "rng_rank1.json").is_file()  # both ranks saved their RNG
    Policy.from_pretrained(ckpt)
    _assert_ranks_agree(run, 4, 2)


@pytest.mark.slow
@pytest.mark.parametrize("uneven", [False, True])
def test_two_processes_at_half_batch_match_one_process(debug_overrides, tmp_path, uneven):
    """update_policy under the 2-process Accelerator, each rank on half of a fixed batch of 8 (and its fixed
    noise), matches 1 process on all 8: the losses and gradient norms of 3 AdamW steps agree, and so does
    every weight to 1e-5, far inside how much the weights move; also when one rank's half is padded and the
    other's is not (uneven). The stream cannot give both world sizes the same samples (see tests/ddp_probe.py)."""
    out = tmp_path / "fixed"
    probe = ["-m", "tests.ddp_probe", "fixed-batch", "--config", str(DEBUG), "--out", str(out), "--batch", "8",
             "--steps", "3", *(["--uneven"] if uneven else []), *debug_overrides]
    one = _run([sys.executable, *probe])
    assert one.returncode == 0, one.stderr[-3000:]
    two = _run([*LAUNCH_2, *probe])
    assert two.returncode == 0, two.stderr[-3000:]
    logs = {n: json.loads((out / f"{n}.json").read_text()) for n in ("world1_rank0", "world2_rank0", "world2_rank1")}
    assert [v["batch"] for v in logs.values()] == [8, 4, 4]
    counts = torch.tensor([logs["world2_rank0"]["count"], logs["world2_rank1"]["count"]])  # valid entries per rank
    assert (counts[0] < counts[1]) == uneven
    halves = torch.tensor([logs["world2_rank0"]["losses"], logs["world2_rank1"]["losses"]])  # (2, steps)
    # each rank's logged loss is its own masked mean: weighted by the ranks' counts, the whole batch's
    weighted = (halves * counts[:, None]).sum(0) / counts.sum()
    torch.testing.assert_close(weighted, torch.tensor(logs["world1_rank0"]["losses"]), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(halves[0], halves[1])  # the ranks did hold different samples
    # the all-reduced gradient is the whole batch's (AdamW alone would hide a sum; per-rank means would
    # weigh the padded half's entries more: up to 12% of a gradient)
    one_norm = torch.tensor(logs["world1_rank0"]["grad_norms"])
    for r in (0, 1):
        torch.testing.assert_close(torch.tensor(logs[f"world2_rank{r}"]["grad_norms"]), one_norm, rtol=1e-5, atol=0)
    init, one_w = load_file(str(out / "initial.safetensors")), load_file(str(out / "world1_rank0.safetensors"))
    two_w = [load_file(str(out / f"world2_rank{r}.safetensors")) for r in (0, 1)]
    moved = max((one_w[k] - init[k]).abs().max().item() for k in init)
    assert moved > 1e-3, moved  # measured 2.5e-3: 100x the tolerance below (measured gap: 1e-7)
    for k in init:
        torch.testing.assert_close(two_w[1][k], two_w[0][k], rtol=0, atol=0, msg=k)  # same update on both ranks
        torch.testing.assert_close(two_w[0][k], one_w[k], rtol=0, atol=1e-5, msg=k)


@pytest.mark.slow
def test_two_process_ddp_on_a_mixture_whose_batches_miss_a_robot(tmp_path):
    """A rare robot is absent from most 2-sample batches, so its adapter gets no gradient there; DDP must expect it."""
    from tests.data.test_mixture import _dataset

    a, b = _dataset(tmp_path, "arm_a", 8, 0), _dataset(tmp_path, "arm_b", 4, 1)
    proc = _run([*LAUNCH_2, "-m", "tests.ddp_probe", "train", "--config", str(DEBUG), f"run_root={tmp_path / 'runs'}",
                 "name=ddp_mix", f"data.sources=[{{path: {a}, weight: 1.0}}, {{path: {b}, weight: 0.02}}]",
                 "train.batch_size=2", "train.steps=6", "train.ckpt_every=3"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = tmp_path / "runs" / "ddp_mix"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["num_processes"] == 2 and summary["end_step"] == 6
    assert Policy.from_pretrained(run / "checkpoints" / "step_6").embodiment_names == ["arm_a", "arm_b"]
    _assert_ranks_agree(run, 6, 3)


@pytest.mark.slow
def test_cli_errors_are_one_line(tmp_path):
    missing = _run([sys.executable, "train.py", "--config", str(DEBUG), f"data.root={tmp_path / 'nothing'}",
                    "data.generate.enabled=false", f"run_root={tmp_path}"])
    assert missing.returncode == 2
    assert "dit-data generate" in missing.stderr and len(missing.stderr.strip().splitlines()) == 1
    unknown = _run([sys.executable, "train.py", "--config", str(DEBUG), "train.stepz=3"])
    assert unknown.returncode == 2 and "train.stepz" in unknown.stderr
    assert len(unknown.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_eval_harness_on_a_trained_checkpoint(debug_overrides, tmp_path):
    """The report of a trained checkpoint agrees with its episodes, and the episodes with the policy calls."""
    import functools
    import math

    from dit_policy.envs.metaworld_env import INSTRUCTIONS, episode_seed
    from dit_policy.eval.suites import evaluate, wilson_interval

    cfg = load_config(DEBUG, debug_overrides + ["name=evalme"])
    train(cfg)
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    rows: list[int] = []  # batch size of every policy call
    predict = policy.predict_action_chunk

    @functools.wraps(predict)
    def counting(obs, instruction, *args, **kw):
        rows.append(len(instruction))
        return predict(obs, instruction, *args, **kw)

    policy.predict_action_chunk = counting
    max_steps = 22  # not a multiple of action_exec (4): the last chunk of a failed episode is cut short
    report = evaluate(policy, episodes_per_task=1, seed=0, out_dir=tmp_path / "eval", workers=1,
                      tasks=DEBUG_TASKS, progress=False, max_steps=max_steps)
    episodes = report["episodes"]
    assert [e["eval"] for e in episodes] == ["main"] * 2 + ["heldout"] * 2 + ["swap"] * 2
    for e in episodes:
        k = DEBUG_TASKS.index(e["env_task"])
        asked = DEBUG_TASKS[(k + 1) % 2] if e["eval"] == "swap" else e["env_task"]
        assert e["task"] == asked and e["seed"] == episode_seed("eval", 0, e["env_task"], 0)
        assert e["instruction"] in INSTRUCTIONS[asked][1 if e["eval"] == "heldout" else 0]
        assert 1 <= e["steps"] <= max_steps and (e["success"] or e["steps"] == max_steps)  # fails run out
    assert [e["env_task"] for e in episodes[:2]] == DEBUG_TASKS
    # the policy was asked for one chunk per action_exec steps of every episode (receding horizon)
    assert sum(rows) == sum(math.ceil(e["steps"] / policy.action_exec) for e in episodes)
    main = episodes[:2]
    n_ok = sum(e["success"] for e in main)
    assert report["num_episodes"] == 2 and report["episodes_per_task"] == 1 and report["max_steps"] == max_steps
    assert report["per_task"] == {e["env_task"]: float(e["success"]) for e in main}
    assert report["mean_success"] == n_ok / 2 and report["ci95"] == list(wilson_interval(n_ok, 2))
    assert report["heldout"]["per_task"] == {e["env_task"]: float(e["success"]) for e in episodes[2:4]}
    assert report["instruction_swap"]["per_task"] == {e["env_task"]: float(e["success"]) for e in episodes[4:]}
    written = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert written["episodes"] == episodes and written["per_task"] == report["per_task"]
    assert (tmp_path / "eval" / "success.png").stat().st_size > 1000


@pytest.mark.slow
def test_debug_with_cameras_generates_and_trains(tmp_path):
    """The image path end to end: demos rendered with a camera, decoded in the stream, a timm encoder."""
    cfg = load_config(DEBUG, [f"data.root={tmp_path / 'cam_data'}", f"run_root={tmp_path / 'runs'}", "name=cams",
                              "data.generate.episodes_per_task=1", "data.generate.cameras=[corner2]",
                              "data.generate.image_size=32", "data.generate.codec=jpeg",
                              "policy.vision.model=test_resnet", "policy.vision.cameras=[corner2]",
                              "policy.vision.image_size=32", "train.steps=2", "train.ckpt_every=2"])
    summary = train(cfg)
    assert summary["end_step"] == 2 and summary["final_loss"] is not None
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert policy.vision is not None and policy.vision.cameras == ["corner2"]
    obs = {"state": torch.zeros(1, 2, 39), "images": {"corner2": torch.zeros(1, 2, 3, 32, 32, dtype=torch.uint8)}}
    assert policy.predict_action_chunk(obs, ["reach the goal"]).shape == (1, 8, 4)


def test_two_robot_mixture_trains_one_checkpoint(debug_data, tmp_path):
    from tests.data.test_mixture import _dataset

    other = _dataset(tmp_path, "arm_b", 6, seed=3)
    cfg = load_config(DEBUG, [f"run_root={tmp_path / 'runs'}", "name=mix", "data.generate.enabled=false",
                              f"data.sources=[{{path: {debug_data}, weight: 0.7}}, {{path: {other}, weight: 0.3}}]",
                              "train.steps=2", "train.ckpt_every=2"])
    summary = train(cfg)
    assert summary["end_step"] == 2
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert policy.embodiment_names == ["sawyer_metaworld", "arm_b"]
    sawyer = policy.predict_action_chunk({"state": torch.zeros(1, 2, 39)}, ["reach the goal"])
    arm_b = policy.predict_action_chunk({"state": torch.zeros(1, 2, 7)}, ["move arm_b"], embodiment="arm_b")
    assert sawyer.shape == (1, 8, 4) and arm_b.shape == (1, 8, 2)
