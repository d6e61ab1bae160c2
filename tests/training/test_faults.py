"""Faults during training: kill -9 anywhere (also mid-checkpoint), damaged checkpoints, a failing disk, a NaN
batch, a dead DataLoader worker, a planted pickle. Each ends either in a bit-identical resume or in a one-line
error that names what broke, with the earlier checkpoints intact."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dit_policy.config import load_config
from dit_policy.training.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    verify_checkpoint,
)
from dit_policy.training.loop import TrainingError, train
from tests.conftest import REPO

DEBUG = REPO / "configs" / "debug.yaml"


def weights(ckpt: Path) -> dict:
    """Raw + EMA weights of a checkpoint."""
    return load_file(str(ckpt / "train_state" / "model.safetensors")) | {
        f"ema.{k}": v for k, v in load_file(str(ckpt / "model.safetensors")).items()}


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:  # one process on the CPU: the same ops in the same order
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def cli(overrides: list[str], fault: str | None = None, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("DIT_POLICY_FAULT", None)
    if fault:
        env["DIT_POLICY_FAULT"] = fault
    return subprocess.run([sys.executable, "train.py", "--config", str(DEBUG), "train.threads=1", *overrides],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600, **kw)


@pytest.fixture(scope="module")
def uninterrupted(debug_data, tmp_path_factory) -> dict:
    """The uninterrupted run, as a fresh process like the killed and resumed ones (the same ops in the same
    order: an in-process run after other tests may start from other thread settings)."""
    root = tmp_path_factory.mktemp("full")
    proc = cli([f"data.root={debug_data}", f"run_root={root}", "data.generate.enabled=false", "name=full"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    return weights(root / "full" / "checkpoints" / "step_4")


def flip_a_bit(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("point", ["ckpt_4_files", pytest.param("step_3", marks=pytest.mark.slow),
                                   pytest.param("ckpt_4_manifest", marks=pytest.mark.slow),
                                   pytest.param("ckpt_4_link", marks=pytest.mark.slow)])
def test_kill_9_then_resume_is_bit_identical(debug_overrides, uninterrupted, point):
    proc = cli(debug_overrides + ["name=killed"], fault=f"kill@{point}")
    assert proc.returncode == -9, proc.stderr[-2000:]  # SIGKILL: no handler ran
    run = Path(debug_overrides[1].split("=", 1)[1]) / "killed"
    steps = [c.name for c in list_checkpoints(run)]
    assert steps == (["step_2", "step_4"] if point == "ckpt_4_link" else ["step_2"])
    resumed = cli(debug_overrides + ["name=killed", "resume=true"])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert_same(weights(run / "checkpoints" / "step_4"), uninterrupted)
    assert (run / "checkpoints" / "last").resolve().name == "step_4"
    assert not list((run / "checkpoints").glob(".tmp*"))  # the torn temp dir was replaced and renamed


def test_damaged_checkpoints_are_never_last_and_resume_falls_back(debug_overrides, capsys):
    cfg = load_config(DEBUG, debug_overrides + ["name=damaged", "train.steps=6", "train.stop_at=6"])
    train(cfg)
    ckpts = cfg.run_dir / "checkpoints"
    flip_a_bit(ckpts / "step_6" / "train_state" / "optimizer.safetensors")
    torn = ckpts / "step_4" / "model.safetensors"
    torn.write_bytes(torn.read_bytes()[:100])
    with pytest.raises(CheckpointError) as err:
        verify_checkpoint(ckpts / "step_6")
    msg = str(err.value)
    assert "train_state/optimizer.safetensors" in msg and "corrupt" in msg and "\n" not in msg
    with pytest.raises(CheckpointError, match=r"step_4/model.safetensors is torn"):
        verify_checkpoint(ckpts / "step_4")
    assert latest_checkpoint(cfg.run_dir) == ckpts / "step_2"
    capsys.readouterr()
    summary = train(load_config(DEBUG, debug_overrides + ["name=damaged", "train.steps=6", "resume=true"]))
    out = capsys.readouterr().out
    assert summary["start_step"] == 2 and "skipping damaged checkpoint" in out and "step_6" in out
    assert f"Resumed from {ckpts / 'step_2'}" in out
    verify_checkpoint(ckpts / "step_6")  # rewritten whole by the resumed run


def test_cli_resume_of_a_damaged_checkpoint_explicitly_is_one_line(debug_overrides, tmp_path):
    from dit_policy.training.checkpoint import load_checkpoint

    cfg = load_config(DEBUG, debug_overrides + ["name=explicit", "train.steps=2"])
    train(cfg)
    ckpt = cfg.run_dir / "checkpoints" / "step_2"
    (ckpt / "trainer.json").write_text('{"step": 3}')  # a same-size edit: only the checksum tells
    with pytest.raises(CheckpointError, match=r"step_2/trainer.json is (corrupt|torn)"):
        load_checkpoint(None, ckpt, None)


def test_damaged_weights_never_load_for_inference(debug_overrides, tmp_path):
    """Policy.from_pretrained (dit-eval, init_from, robot loops) checks a training checkpoint's manifest: one
    flipped byte near the end of model.safetensors (inside the tensor data, so safetensors itself reads it
    happily) is refused, naming the file, by the API and by dit-eval as one line."""
    from dit_policy.models.policy import Policy

    cfg = load_config(DEBUG, debug_overrides + ["name=flipped", "train.steps=2"])
    train(cfg)
    ckpt = cfg.run_dir / "checkpoints" / "step_2"
    Policy.from_pretrained(ckpt)  # intact: loads
    exported = tmp_path / "exported"
    Policy.from_pretrained(ckpt).save_pretrained(exported)  # no manifest: nothing to check, loads
    weights_file = ckpt / "model.safetensors"
    data = bytearray(weights_file.read_bytes())
    data[-3] ^= 0x01  # the last float's mantissa: still a valid file
    weights_file.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"step_2/model.safetensors is corrupt"):
        Policy.from_pretrained(cfg.run_dir / "checkpoints" / "last")
    Policy.from_pretrained(exported)
    env = {**os.environ, "WANDB_MODE": "offline", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "dit_policy.eval.cli", "--checkpoint", str(ckpt), "--suite",
                           "metaworld-mt10", "--episodes-per-task", "1", "--out", str(tmp_path / "eval")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and not (tmp_path / "eval" / "report.json").exists()
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "model.safetensors is corrupt" in lines[0], proc.stderr[-2000:]


def test_failing_disk_write_keeps_earlier_checkpoints(debug_overrides, monkeypatch):
    cfg = load_config(DEBUG, debug_overrides + ["name=disk"])
    monkeypatch.setenv("DIT_POLICY_FAULT", "oserror@ckpt_4_files")
    with pytest.raises(CheckpointError) as err:
        train(cfg)
    assert "No space left on device" in str(err.value) and "earlier checkpoints are untouched" in str(err.value)
    ckpts = cfg.run_dir / "checkpoints"
    assert [c.name for c in list_checkpoints(cfg.run_dir)] == ["step_2"]
    verify_checkpoint(ckpts / "step_2")
    assert (ckpts / "last").resolve().name == "step_2" and not list(ckpts.glob(".tmp*"))


def test_an_os_error_is_one_line_from_the_cli(debug_overrides, tmp_path):
    """An OSError (here: a run root below a plain file, so the run dir cannot be made) ends as one line."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    over = [o for o in debug_overrides if not o.startswith("run_root=")] + [f"run_root={blocker / 'runs'}"]
    proc = cli(over + ["name=os"])
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.strip().splitlines() if not line.startswith("train:")]
    assert len(lines) == 1 and lines[0].startswith("error: [Errno") and "a_file" in lines[0], proc.stderr


def test_nan_batch_stops_naming_step_and_keys_and_keeps_the_checkpoint(debug_overrides, monkeypatch):
    cfg = load_config(DEBUG, debug_overrides + ["name=nan_batch"])
    monkeypatch.setenv("DIT_POLICY_FAULT", "nan@batch_2")
    with pytest.raises(TrainingError) as err:
        train(cfg)
    msg = str(err.value)
    assert "non-finite loss" in msg and "at step 2" in msg and "batch keys: " in msg
    first_key = msg.split("batch keys: ")[1].split(",")[0]
    assert ":" in first_key and "__" in first_key  # "<episode key>:<window step>"
    assert [c.name for c in list_checkpoints(cfg.run_dir)] == ["step_2"]
    verify_checkpoint(cfg.run_dir / "checkpoints" / "step_2")


class _Marker:
    """Unpickling it would create the marker file (what a malicious checkpoint would do instead)."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def test_a_planted_pickle_is_never_executed_on_resume(debug_overrides, tmp_path):
    train(load_config(DEBUG, debug_overrides + ["name=planted", "train.stop_at=2"]))
    state = Path(debug_overrides[1].split("=", 1)[1]) / "planted" / "checkpoints" / "step_2" / "train_state"
    marker = tmp_path / "pwned"
    for name in ("custom_checkpoint_0.pkl", "random_states_0.pkl", "optimizer.bin", "scheduler.bin"):
        (state / name).write_bytes(pickle.dumps(_Marker(str(marker))))
    pickle.loads((state / "optimizer.bin").read_bytes())  # the plant works when unpickled ...
    assert marker.exists()
    marker.unlink()
    summary = train(load_config(DEBUG, debug_overrides + ["name=planted", "resume=true"]))
    assert summary["start_step"] == 2 and not marker.exists()  # ... and resume never unpickled it
    verify_checkpoint(state.parent.parent / "step_4")


KILLS = 10  # the worker's death surfaces on a different line from run to run: try it many times


@pytest.mark.slow
def test_dead_dataloader_worker_stops_clearly_then_resumes(debug_overrides, busy_core):
    """kill -9 of a DataLoader worker at step 2, KILLS times beside a busy core: every run ends in the one
    line naming the step and exit code 2 (never torch's traceback), and resuming gives the uninterrupted
    run's weights."""
    over = debug_overrides + ["name=worker", "data.num_workers=1"]
    for attempt in range(KILLS):
        proc = cli(over + (["resume=true"] if attempt else []), fault="kill_worker@batch_2")  # dies at 2 again
        assert proc.returncode == 2, f"attempt {attempt}: {proc.stderr[-2000:]}"
        err = [line for line in proc.stderr.strip().splitlines() if not line.startswith("train:")]  # minus tqdm
        assert len(err) == 1 and "DataLoader worker died at step 2" in err[0], f"attempt {attempt}: {proc.stderr}"
    resumed = cli(over + ["resume=true"])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    full = cli(debug_overrides + ["name=worker_full", "data.num_workers=1"])
    assert full.returncode == 0, full.stderr[-2000:]
    run_root = Path(debug_overrides[1].split("=", 1)[1])
    assert_same(weights(run_root / "worker" / "checkpoints" / "step_4"),
                weights(run_root / "worker_full" / "checkpoints" / "step_4"))


LAUNCH_2 = [sys.executable, "-m", "accelerate.commands.launch", "--config_file", "launch/cpu_2proc.yaml"]


def probe(world: int, overrides: list[str], fault: str | None = None, fault_rank: int | None = None):
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("DIT_POLICY_FAULT", None)
    if fault:
        env["DIT_POLICY_FAULT"], env["DIT_POLICY_FAULT_RANK"] = fault, str(fault_rank)
    launch = LAUNCH_2 if world == 2 else [sys.executable]
    return subprocess.run([*launch, "-m", "tests.keys_probe", "--config", str(DEBUG), *overrides], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)


def step_keys(run: Path, start: int) -> dict[int, list[str]]:
    """{step: the keys of all ranks' batches of that step, rank 0's first}."""
    files = sorted((run / "keys").glob(f"rank*_from{start}.json"))
    ranks = [json.loads(f.read_text())["steps"] for f in files]
    return {int(s): [k for r in ranks for k in r[s]] for s in ranks[0]}


@pytest.mark.slow
@pytest.mark.parametrize("before,after", [(2, 1), (1, 2)])
def test_resume_at_another_world_size_trains_on_the_uninterrupted_samples(debug_overrides, before, after):
    """data.order=global, global batch 8 kept (batch_size 8 / world): the resumed run's steps train on exactly
    the uninterrupted 1-process run's samples, step for step (key accounting), and the log says so."""
    common = debug_overrides + ["data.order=global"]
    full = probe(1, common + ["name=full1", "train.batch_size=8"])
    assert full.returncode == 0, full.stderr[-2000:]
    run_root = Path(debug_overrides[1].split("=", 1)[1])
    want = step_keys(run_root / "full1", 0)
    assert sorted(want) == [0, 1, 2, 3] and all(len(k) == 8 for k in want.values())
    name = f"cut{before}to{after}"
    cut = probe(before, common + [f"name={name}", f"train.batch_size={8 // before}", "train.stop_at=2"])
    assert cut.returncode == 0, cut.stderr[-2000:]
    resumed = probe(after, common + [f"name={name}", f"train.batch_size={8 // after}", "resume=true"])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"continuing at global sample 16 (world size {before} -> {after})" in resumed.stdout
    got = step_keys(run_root / name, 0) | step_keys(run_root / name, 2)
    assert got == want
    seen = [k for s in sorted(got) for k in got[s]]
    assert len(seen) == len(set(seen)) == 32  # 4 steps x 8 windows, none twice, none skipped


@pytest.mark.slow
def test_a_killed_ddp_rank_ends_the_other_and_the_run_resumes(debug_overrides):
    over = debug_overrides + ["name=rankkill"]
    proc = probe(2, over, fault="kill@step_3", fault_rank=1)
    assert proc.returncode != 0
    assert "SIGKILL" in proc.stderr or "Signal 9" in proc.stderr, proc.stderr[-2000:]
    run = Path(debug_overrides[1].split("=", 1)[1]) / "rankkill"
    assert [c.name for c in list_checkpoints(run)] == ["step_2"]
    resumed = probe(2, over + ["resume=true"])
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads((run / "summary.json").read_text())["start_step"] == 2
    verify_checkpoint(run / "checkpoints" / "step_4")



def test_a_failing_shard_write_keeps_earlier_checkpoints(debug_overrides, monkeypatch):
    """The sharded format's own write (inside dcp.save) failing is the same one line naming the file, with
    step_2 and `last` untouched."""
    import errno

    import dit_policy.training.checkpoint as checkpoint

    real = checkpoint.save_file

    def full_disk(tensors, path, **kw):
        if ".tmp-step_4" in path and "sharded" in path:
            raise OSError(errno.ENOSPC, "No space left on device", path)
        return real(tensors, path, **kw)

    monkeypatch.setattr(checkpoint, "save_file", full_disk)
    cfg = load_config(DEBUG, debug_overrides + ["name=disk_sharded", "train.checkpoint_format=sharded"])
    with pytest.raises(CheckpointError) as err:
        train(cfg)
    assert "No space left on device" in str(err.value) and "shard-00001" in str(err.value), err.value
    ckpts = cfg.run_dir / "checkpoints"
    assert [c.name for c in list_checkpoints(cfg.run_dir)] == ["step_2"]
    verify_checkpoint(ckpts / "step_2")
    assert (ckpts / "step_2" / "train_state" / "sharded").is_dir()  # step_2 itself was written sharded
    assert (ckpts / "last").resolve().name == "step_2" and not list(ckpts.glob(".tmp*"))
