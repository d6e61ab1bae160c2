"""Sharded checkpoints (issue 22, part 3): under FSDP each rank writes its own rows with torch.distributed.checkpoint
(safetensors, offsets in the headers, nothing pickled), and the state loads back exactly at another world size,
with or without FSDP, while a checkpoint that does not fit the run, a stray file or a flipped byte stops with
one line. The states are built and compared by tests/dcp_probe.py, through the loop's own functions."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from dit_policy.training.checkpoint import SHARDED, CheckpointError, verify_checkpoint
from tests.conftest import REPO
from tests.training.test_scale import _env, _launch

LAUNCHES = {"fsdp": "launch/fsdp_cpu_2proc.yaml", "ddp": "launch/cpu_2proc.yaml"}


def _probe(mode: str, run: Path, data: Path, *overrides: str, launch: str | None = None) -> None:
    head = _launch(LAUNCHES[launch]) if launch else [sys.executable]
    args = [*head, "-m", "tests.dcp_probe", mode, str(run), "--config", str(REPO / "configs" / "debug.yaml"),
            f"data.root={data}", "data.generate.enabled=false", *overrides]
    proc = subprocess.run(args, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]


def _state(run: Path, name: str) -> tuple[dict, dict]:
    return load_file(str(run / f"{name}.safetensors")), json.loads((run / f"{name}.json").read_text())


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:  # exact on any CPU: no arithmetic between the two sides, loading copies the saved bytes into
        # another layout (the same values gathered the same way)
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


@pytest.fixture(scope="module")
def fsdp_saved(debug_data, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("dcp") / "fsdp"
    _probe("save", run, debug_data, launch="fsdp")
    return run


@pytest.mark.slow
def test_each_fsdp_rank_writes_only_its_own_rows(fsdp_saved):
    ckpt = fsdp_saved / "checkpoints" / "step_2"
    saved, info = _state(fsdp_saved, "probe_save_fsdp_w2")
    assert info["distributed_type"] == "FSDP"
    assert not (ckpt / "train_state" / "model.safetensors").exists()  # nothing gathered
    assert not (ckpt / "train_state" / "optimizer.safetensors").exists()
    files = sorted((ckpt / SHARDED).iterdir())
    assert len(files) == 2
    per_rank = []
    for f in files:
        with safe_open(str(f), framework="pt") as handle:
            per_rank.append({k: handle.get_slice(k).get_shape() for k in handle.keys()})
    full = {k: v.numel() for k, v in saved.items()}
    for kind in ("model/", "optim/", "ema/"):
        total = sum(n for k, n in full.items() if k.startswith(kind))
        held = [sum(torch.Size(s).numel() for k, s in rank.items() if k.startswith(kind)) for rank in per_rank]
        assert all(0 < h < total for h in held), (kind, held, total)  # each rank: a part, not the whole
    model_rows = sum(torch.Size(s).numel() for rank in per_rank for k, s in rank.items() if k.startswith("model/"))
    assert model_rows == sum(n for k, n in full.items() if k.startswith("model/"))  # the parts make the whole
    listed = verify_checkpoint(ckpt)["files"]
    assert all(name.endswith((".json", ".safetensors")) for name in listed)  # nothing pickled


@pytest.mark.slow
@pytest.mark.parametrize("launch", ["fsdp", "ddp", None], ids=["fsdp_2", "ddp_2", "one_process"])
def test_a_sharded_checkpoint_loads_exactly_at_any_layout(fsdp_saved, debug_data, launch):
    _probe("load", fsdp_saved, debug_data, launch=launch)
    kind = {"fsdp": "fsdp_w2", "ddp": "multi_cpu_w2", None: "no_w1"}[launch]
    saved, saved_info = _state(fsdp_saved, "probe_save_fsdp_w2")
    loaded, info = _state(fsdp_saved, f"probe_load_{kind}")
    _assert_same(loaded, saved)
    assert (info["lr"], info["ema_step"]) == (saved_info["lr"], saved_info["ema_step"]) and info["ema_step"] == 2


@pytest.mark.slow
def test_a_one_process_sharded_checkpoint_resumes_under_fsdp(debug_data, tmp_path):
    run = tmp_path / "one"
    _probe("save", run, debug_data, "train.checkpoint_format=sharded")
    assert len(list((run / "checkpoints" / "step_2" / SHARDED).iterdir())) == 1
    _probe("load", run, debug_data, launch="fsdp")
    _assert_same(_state(run, "probe_load_fsdp_w2")[0], _state(run, "probe_save_no_w1")[0])


def _load_error(run: Path, data: Path, *overrides: str) -> str:
    args = [sys.executable, "-m", "tests.dcp_probe", "load", str(run), "--config",
            str(REPO / "configs" / "debug.yaml"), f"data.root={data}", "data.generate.enabled=false", *overrides]
    proc = subprocess.run(args, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0
    return proc.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("fmt", ["sharded", "full"])
def test_a_checkpoint_of_another_model_is_one_line_in_either_format(debug_data, tmp_path, fmt):
    run = tmp_path / fmt
    _probe("save", run, debug_data, f"train.checkpoint_format={fmt}")
    prefix = "model/" if fmt == "sharded" else ""
    shallow = _load_error(run, debug_data, "policy.dit.depth=1")  # the checkpoint's second block would be dropped
    assert "does not fit this run's model: it holds " + prefix + "trunk.blocks.1." in shallow, shallow
    wide = _load_error(run, debug_data, "policy.dit.width=64")
    assert "does not fit this run's model" in wide and "is [32, 384] there and [64, 384] here" in wide, wide


def test_a_stray_or_damaged_shard_is_never_read(fsdp_saved, tmp_path, debug_data):
    run = tmp_path / "copy"
    shutil.copytree(fsdp_saved / "checkpoints", run / "checkpoints", symlinks=True)
    ckpt = run / "checkpoints" / "step_2"
    first = sorted((ckpt / SHARDED).iterdir())[0]
    stray = ckpt / SHARDED / "shard-00003-model-00001-of-00001.safetensors"
    shutil.copy(first, stray)  # not in the manifest: the reader would open it
    line = _load_error(run, debug_data)
    assert "holds train_state/sharded/shard-00003" in line and "manifest does not list" in line, line
    stray.unlink()
    data = bytearray(first.read_bytes())
    data[-3] ^= 0xFF
    first.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="shard-00001"):
        verify_checkpoint(ckpt)
