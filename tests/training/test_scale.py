"""Scale-out on the CPU (issue 13, parts 1-2): FSDP2 against DDP, FSDP's sharded resume and full export, two
machines (two `accelerate launch`es) on one host, and the command launch/slurm.sh builds.

Every run is the real train.py entry under `accelerate launch`, wrapped by tests/scale_probe.py, which records
from inside the loop what actually ran (accelerate's distributed type, DTensor parameters, FSDP units, ranks)
and each rank's final full weights: an FSDP config that silently trained as DDP would fail here.
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dit_policy.models.policy import Policy
from tests.conftest import REPO

DEBUG = REPO / "configs" / "debug.yaml"
PROBE = ["-m", "tests.scale_probe", "--config", str(DEBUG)]
STEPS = 4  # configs/debug.yaml: 4 steps, checkpoints at 2 and 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra: str) -> dict:
    # the venv's bin first: launch/slurm.sh's command calls `accelerate` by name
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    return {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "PATH": path, **extra}


def _launch(config: str) -> list[str]:
    """`accelerate launch` of a launch/ config on a port nobody else holds (other tests may run beside)."""
    return [sys.executable, "-m", "accelerate.commands.launch", "--config_file", config,
            "--main_process_port", str(_free_port())]


def _run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600, **kw)


def _probe(launch: list[str], root: Path, name: str, *overrides: str) -> Path:
    proc = _run([*launch, *PROBE, f"run_root={root}", f"name={name}", *overrides])
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root / name


def _reports(run: Path) -> list[dict]:
    return [json.loads((run / "rank_report" / f"rank{r}.json").read_text()) for r in (0, 1)]


def _final(run: Path, rank: int = 0) -> dict:
    return load_file(str(run / "rank_report" / f"rank{rank}.safetensors"))


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max((a[k] - b[k]).abs().max().item() for k in a)


@pytest.fixture(scope="module")
def scale_root(debug_data, tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("scale_runs")
    return root, [f"data.root={debug_data}", "data.generate.enabled=false"]


@pytest.fixture(scope="module")
def ddp_run(scale_root) -> Path:
    root, data = scale_root
    return _probe(_launch("launch/cpu_2proc.yaml"), root, "ddp", *data)


@pytest.fixture(scope="module")
def fsdp_run(scale_root) -> Path:
    root, data = scale_root
    return _probe(_launch("launch/fsdp_cpu_2proc.yaml"), root, "fsdp", *data)


@pytest.mark.slow
def test_fsdp_launch_shards_the_policy_inside_the_loop(fsdp_run, ddp_run):
    fsdp, ddp = _reports(fsdp_run), _reports(ddp_run)
    for rank, rep in enumerate(fsdp):
        assert (rep["process_index"], rep["num_processes"], rep["distributed_type"]) == (rank, 2, "FSDP")
        assert rep["fsdp_module"] and rep["fsdp_dit_blocks"] == rep["dit_blocks"] > 0  # DiTBlock is the unit
        assert rep["dtensor_params"] == rep["params"]
        assert rep["local_numel"] < rep["full_numel"]  # each rank holds only its rows
    assert fsdp[0]["local_numel"] + fsdp[1]["local_numel"] == fsdp[0]["full_numel"]
    for rep in ddp:  # the baseline really is DDP: whole replicas, no DTensors
        assert rep["distributed_type"] == "MULTI_CPU" and not rep["fsdp_module"] and rep["dtensor_params"] == 0
        assert rep["local_numel"] == rep["full_numel"] == fsdp[0]["full_numel"]


@pytest.mark.slow
def test_fsdp_trains_like_ddp_and_exports_a_full_policy(fsdp_run, ddp_run):
    """Same data and noise per rank (the stream splits by rank, seeds by rank): only the gradient reduction differs.
    DDP all-reduces bucketed gradients, FSDP2 reduce-scatters per DiTBlock with its own pre/post division, so
    the averaged gradient differs in its last float32 bits (float addition is not associative); AdamW's update
    carries that relative ~1e-7 gap over. Measured after 4 steps: losses equal to print precision, weights
    3e-8 apart; the tolerances (losses rtol 1e-5, weights atol 1e-5) sit 300x above that and 100x below how far
    the weights move."""
    fsdp, ddp = _reports(fsdp_run), _reports(ddp_run)
    for r in (0, 1):
        assert len(fsdp[r]["losses"]) == len(ddp[r]["losses"]) == STEPS
        torch.testing.assert_close(torch.tensor(fsdp[r]["losses"]), torch.tensor(ddp[r]["losses"]), rtol=1e-5,
                                   atol=1e-6)
    assert fsdp[0]["weights_sha256"] == fsdp[1]["weights_sha256"]  # gathered shards: one model on both ranks
    final_f, final_d = _final(fsdp_run), _final(ddp_run)
    earlier = load_file(str(ddp_run / "checkpoints" / "step_2" / "train_state" / "model.safetensors"))
    moved = _max_diff(final_d, earlier)
    assert moved > 1e-3, moved
    assert _max_diff(final_f, final_d) < 1e-5
    # model.safetensors: the full EMA policy gathered from the shards, loadable in this one process
    ckpt = fsdp_run / "checkpoints" / "step_4"
    exported = load_file(str(ckpt / "model.safetensors"))
    assert _max_diff(exported, load_file(str(ddp_run / "checkpoints" / "step_4" / "model.safetensors"))) < 1e-5
    policy = Policy.from_pretrained(ckpt)
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(v, exported[k], rtol=0, atol=0, msg=k)  # exact: loaded from that file
    chunk = policy.predict_action_chunk({"state": torch.zeros(2, 2, 39)}, ["close the drawer"] * 2)
    assert chunk.shape == (2, 8, 4) and torch.isfinite(chunk).all()


@pytest.mark.slow
def test_fsdp_checkpoint_resumes_bit_identically(fsdp_run, scale_root):
    """2 steps, stop, resume=true to 4 under FSDP: the same ops in the same order as the uninterrupted run, so
    the gathered weights and the exported EMA policy are equal bit for bit. The checkpoint is sharded (the
    default under FSDP: each rank's rows of the weights, optimizer and EMA in its own file, none gathered), so
    every rank's part, the EMA's too, must come back: losing one would break this. The gathered format
    (train.checkpoint_format=full) resumes bit for bit as well."""
    root, data = scale_root
    launch = _launch("launch/fsdp_cpu_2proc.yaml")
    full = _reports(fsdp_run)[0]["full_numel"]
    for name, fmt in (("fsdp_cut", "auto"), ("fsdp_cut_full", "full")):
        _probe(launch, root, name, *data, "train.stop_at=2", f"train.checkpoint_format={fmt}")
        state = root / name / "checkpoints" / "step_2" / "train_state"
        if fmt == "full":  # gathered onto the main process
            assert sum(v.numel() for v in load_file(str(state / "model.safetensors")).values()) >= full
            assert sum(v.numel() for v in load_file(str(state / "ema.safetensors")).values()) == full
        else:
            shards = [load_file(str(f)) for f in sorted((state / "sharded").iterdir())]
            ema = [sum(v.numel() for k, v in shard.items() if k.startswith("ema/")) for shard in shards]
            assert len(shards) == 2 and sum(ema) == full and max(ema) < full  # each rank: its rows only
            assert not (state / "model.safetensors").exists()
    for name in ("fsdp_cut_full", "fsdp_cut"):
        cut = _probe(launch, root, name, *data, "resume=true")
        _assert_resumed_like(cut, fsdp_run)


def _assert_resumed_like(cut: Path, fsdp_run: Path) -> None:
    summary = json.loads((cut / "summary.json").read_text())
    assert (summary["start_step"], summary["end_step"], summary["num_processes"]) == (2, STEPS, 2)
    assert [len(r["losses"]) for r in _reports(cut)] == [2, 2] and _reports(cut)[0]["distributed_type"] == "FSDP"
    resumed, uninterrupted = _final(cut), _final(fsdp_run)
    for k in uninterrupted:
        # exact: the same ops on the same batches in the same order
        torch.testing.assert_close(resumed[k], uninterrupted[k], rtol=0, atol=0, msg=k)
    ema_cut, ema_full = (load_file(str(r / "checkpoints" / "step_4" / "model.safetensors")) for r in (cut, fsdp_run))
    for k in ema_full:
        # exact: the same ops on the same batches in the same order
        torch.testing.assert_close(ema_cut[k], ema_full[k], rtol=0, atol=0, msg=k)


def test_cpu_fsdp_needs_fsdp2(monkeypatch):
    """FSDP1 (FullyShardedDataParallel) is not what launch/fsdp*.yaml ask for, and the CPU path only re-applies
    FSDP2: a version-1 launch config is a one-line config error, not a silent fallback."""
    from accelerate import Accelerator

    from dit_policy.config import ConfigError
    from dit_policy.training.sharding import enable_cpu_fsdp

    monkeypatch.setenv("FSDP_VERSION", "1")
    with pytest.raises(ConfigError, match="fsdp_version: 2, got 1"):
        enable_cpu_fsdp(Accelerator(cpu=True))


def _slurm_command(tmp_path: Path, *train_args: str, **env: str | None) -> subprocess.CompletedProcess:
    """launch/slurm.sh in dry-run mode under fake SLURM_* values; `scontrol` is a stub listing two hosts."""
    fake = tmp_path / "fakebin"
    fake.mkdir(exist_ok=True)
    (fake / "scontrol").write_text('#!/bin/sh\n[ "$1 $2 $3" = "show hostnames node[07-08]" ] || exit 3\n'
                                   "echo 127.0.0.1\necho node08\n")
    (fake / "scontrol").chmod(0o755)
    env = {"DIT_DRY_RUN": "1", "SLURM_JOB_NODELIST": "node[07-08]", "SLURM_NNODES": "2", **env}
    full = {k: v for k, v in _env(**env).items() if v is not None}  # None: the variable is unset
    full["PATH"] = f"{fake}{os.pathsep}{full['PATH']}"
    return subprocess.run(["bash", "launch/slurm.sh", *train_args], cwd=REPO, env=full, capture_output=True,
                          text=True, timeout=60)


def test_slurm_script_builds_the_multi_node_launch(tmp_path):
    proc = _slurm_command(tmp_path, "--config", "configs/debug.yaml", "name=two words", "train.steps=4",
                          SLURM_GPUS_PER_NODE="a100:4", MASTER_PORT="29999")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == (
        "accelerate launch --config_file launch/multi_node.yaml --num_machines 2 --num_processes 8 "
        "--machine_rank $SLURM_NODEID --main_process_ip 127.0.0.1 --main_process_port 29999 train.py "
        "--config configs/debug.yaml name=two\\ words train.steps=4\n")
    # GPUS_PER_NODE wins over SLURM's count; without arguments nothing trails train.py
    plain = _slurm_command(tmp_path, SLURM_GPUS_PER_NODE="8", GPUS_PER_NODE="1")
    assert plain.stdout.endswith("--num_processes 2 --machine_rank $SLURM_NODEID --main_process_ip 127.0.0.1 "
                                 "--main_process_port 29500 train.py\n")
    missing = _slurm_command(tmp_path, SLURM_NNODES=None)  # outside a job
    assert missing.returncode != 0 and "SLURM_NNODES" in missing.stderr  # set -u stops it, naming the variable


@pytest.mark.slow
def test_two_machines_on_one_host_run_the_slurm_launch(tmp_path, scale_root, ddp_run):
    """The per-node command launch/slurm.sh builds (multi_node.yaml with its values overridden), started twice
    as srun would, with SLURM_NODEID 0 and 1: two launchers (torchrun agents) meet at 127.0.0.1:<port>."""
    root, data = scale_root
    port = _free_port()
    cmd = _slurm_command(tmp_path, GPUS_PER_NODE="1", MASTER_PORT=str(port))
    assert cmd.returncode == 0, cmd.stderr
    args = shlex.split(cmd.stdout)
    assert args[:2] == ["accelerate", "launch"] and args[-1] == "train.py"
    # train.py, wrapped to record the ranks; multi_node.yaml says bf16, which now sticks: the config's fp32
    # beats it here, so that the run compares with the fp32 one-machine run below to the bit
    entry = [*PROBE, f"run_root={root}", "name=two_machines", "train.mixed_precision=no", *data]
    procs = []
    for node in ("0", "1"):
        argv = [sys.executable, "-m", "accelerate.commands.launch",
                *[node if a == "$SLURM_NODEID" else a for a in args[2:-1]], *entry]
        procs.append(subprocess.Popen(argv, cwd=REPO, env=_env(SLURM_NODEID=node), stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    run = root / "two_machines"
    reps = _reports(run)
    assert [r["process_index"] for r in reps] == [0, 1] and {r["num_processes"] for r in reps} == {2}
    assert sorted(r["machine_rank"] for r in reps) == [0, 1]  # one rank on each machine ...
    assert sorted(r["slurm_nodeid"] for r in reps) == ["0", "1"]  # ... started by each launcher
    assert [r["local_rank"] for r in reps] == [0, 0] and reps[0]["pid"] != reps[1]["pid"]
    assert {r["distributed_type"] for r in reps} == {"MULTI_CPU"}
    assert reps[0]["weights_sha256"] == reps[1]["weights_sha256"]
    w0, w1 = _final(run, 0), _final(run, 1)
    for k in w0:
        torch.testing.assert_close(w1[k], w0[k], rtol=0, atol=0, msg=k)  # both ranks applied the same update
    # and it is the 2-process run of one machine (same data split and noise; a different rendezvous)
    assert _max_diff(w0, _final(ddp_run)) < 1e-6
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["num_processes"], summary["num_machines"], summary["end_step"]) == (2, 2, STEPS)
    assert json.loads((ddp_run / "summary.json").read_text())["num_machines"] == 1
    assert (run / "checkpoints" / "step_4" / "train_state" / "rng_rank1.json").is_file()  # rank 1 saved its RNG


@pytest.mark.slow
def test_a_main_process_failure_before_a_barrier_reaches_the_other_machine(tmp_path, debug_data):
    """Two machines (two launchers, one rank each, as srun starts them). Rank 0 refuses the run dir
    (checkpoints there, no resume=true) before the ranks first meet: the other machine's launcher cannot see
    that rank die, so rank 1 is told through the meeting itself and stops with its own one-line error. Before,
    rank 1 sat in a barrier until rank 0's connection dropped, then crashed with a gloo traceback (measured)."""
    common = [f"data.root={debug_data}", f"run_root={tmp_path / 'runs'}", "data.generate.enabled=false",
              "name=taken", "train.steps=2", "train.threads=1"]
    first = _run([sys.executable, "train.py", "--config", "configs/debug.yaml", *common])
    assert first.returncode == 0, first.stderr[-3000:]
    cmd = _slurm_command(tmp_path, GPUS_PER_NODE="1", MASTER_PORT=str(_free_port()))
    args = shlex.split(cmd.stdout)
    procs = [subprocess.Popen([sys.executable, "-m", "accelerate.commands.launch",
                               *[node if a == "$SLURM_NODEID" else a for a in args[2:-1]], "train.py", "--config",
                               "configs/debug.yaml", *common], cwd=REPO, env=_env(SLURM_NODEID=node),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for node in ("0", "1")]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode != 0 for p in procs)
    said = [[line for line in err.splitlines() if line.startswith("error: ")] for _, err in outs]
    assert any("already holds checkpoints" in e and "main process" not in e for e in said[0]), outs[0][1][-3000:]
    assert any(e.startswith("error: the main process failed: run dir") for e in said[1]), outs[1][1][-3000:]
