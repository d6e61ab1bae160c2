"""The console tools end to end: `dit-eval --checkpoint` on a trained checkpoint, and `dit-data convert
hdf5|zarr|calvin` (with convert's default codec, h264, whose frames must decode close to the source)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data_tools.cli import main as dit_data
from data_tools.shards import read_dataset
from dit_policy.config import load_config
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import train
from tests.conftest import DEBUG_TASKS, REPO

pytestmark = pytest.mark.usefixtures("one_thread")


def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def checkpoint(debug_data, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli_runs")
    cfg = load_config(REPO / "configs" / "debug.yaml", [f"data.root={debug_data}", f"run_root={root}",
                                                         "data.generate.enabled=false", "name=cli", "train.steps=2",
                                                         "train.ckpt_every=2", "train.threads=1"])
    train(cfg)
    return latest_checkpoint(cfg.run_dir)


@pytest.mark.slow  # the subprocess's imports take most of its ~10-20 s
def test_dit_eval_on_a_checkpoint_writes_the_report(checkpoint, tmp_path):
    """`python -m dit_policy.eval.cli` as a user runs it (its spawned env workers re-import it as __main__)."""
    out = tmp_path / "eval"
    proc = _run(["-m", "dit_policy.eval.cli", "--checkpoint", str(checkpoint), "--tasks", ",".join(DEBUG_TASKS),
                 "--episodes-per-task", "1", "--workers", "1", "--inference-steps", "2", "--no-progress",
                 "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["checkpoint"] == str(checkpoint.resolve()) and report["suite"] == "metaworld-mt10"
    assert list(report["per_task"]) == DEBUG_TASKS and report["num_episodes"] == len(DEBUG_TASKS)
    assert report["heldout"] is not None and report["instruction_swap"] is not None
    assert len(report["episodes"]) == 3 * len(DEBUG_TASKS)  # main, held-out and swap episodes
    assert all(t in (out / "report.md").read_text() for t in DEBUG_TASKS)
    assert (out / "success.png").stat().st_size > 0
    lines = proc.stdout.splitlines()
    assert lines[0].startswith(f"{checkpoint.name} on metaworld-mt10 (seed 0, 1 ep/task)")
    for task in DEBUG_TASKS:
        row = next(line.split() for line in lines if line.startswith(task + " "))
        assert float(row[1]) == pytest.approx(report["per_task"][task], abs=0.005)
    assert lines[-1].endswith(f"report written to {out}")


# ---- dit-data convert ----------------------------------------------------------------------------------------
def test_convert_hdf5_through_the_cli(tmp_path):
    from tests.data_tools.test_convert_hdf5 import write_robomimic

    src, out = tmp_path / "image.hdf5", tmp_path / "out"
    arrays = write_robomimic(src, {"demo_0": 5, "demo_1": 3, "demo_2": 4})
    proc = _run(["-m", "data_tools.cli", "convert", "hdf5", str(src), "--out", str(out), "--codec", "png",
                 "--no-progress", "--limit", "2", "--episodes-per-shard", "1", "--embodiment", "lift_arm",
                 "--instruction", "lift the cube", "--key", "state=robot0_eef_pos,robot0_gripper_qpos"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "converted 2 hdf5 episodes (8 frames)" in proc.stdout
    manifest, episodes = read_dataset(out)
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["action_dim"], len(manifest["shards"])) == ("lift_arm", 5, 7, 2)
    assert list(episodes) == ["image__demo_0", "image__demo_1"]
    for name in ("demo_0", "demo_1"):
        ep, a = episodes[f"image__{name}"], arrays[name]
        state = np.concatenate([a["robot0_eef_pos"], a["robot0_gripper_qpos"]], axis=1).astype(np.float32)
        np.testing.assert_array_equal(ep["state"], state)
        np.testing.assert_array_equal(ep["action"], a["actions"])
        np.testing.assert_array_equal(ep["frames"]["agentview_image"], a["agentview_image"])  # png: lossless
        assert {s["instruction"] for s in ep["meta"]["segments"]} == {"lift the cube"}
    again = _run(["-m", "data_tools.cli", "convert", "hdf5", str(src), "--out", str(out), "--no-progress"])
    assert again.returncode != 0 and again.stderr.strip().startswith("dit-data: error: ")
    assert len(again.stderr.strip().splitlines()) == 1


def _smooth_frames(n: int, h: int, w: int) -> np.ndarray:
    """uint8 (n, h, w, 3) gradients drifting over time: what a camera sees, not noise h264 cannot keep."""
    t, y, x, c = np.ogrid[:n, :h, :w, :3]
    return (20 + 4 * x + 4 * y + 6 * t + 20 * c).astype(np.uint8)


def test_convert_zarr_through_the_cli_with_the_default_h264_codec(tmp_path, capsys):
    from tests.data_tools.test_convert_zarr import ENDS, write_replay

    src, out = tmp_path / "pusht_replay.zarr", tmp_path / "out"
    frames = _smooth_frames(ENDS[-1], 16, 12)
    arrays = write_replay(str(src), img=frames)
    assert dit_data(["convert", "zarr", str(src), "--out", str(out), "--no-progress", "--fps", "5"]) == 0
    assert f"converted {len(ENDS)} zarr episodes ({ENDS[-1]} frames)" in capsys.readouterr().out
    manifest, episodes = read_dataset(out)
    assert [(c["name"], c["codec"]) for c in manifest["embodiment"]["cameras"]] == [("img", "h264")]
    assert manifest["embodiment"]["fps"] == 5.0
    decoded = np.concatenate([ep["frames"]["img"] for ep in episodes.values()])  # episode order = source order
    np.testing.assert_array_equal(np.concatenate([ep["action"] for ep in episodes.values()]), arrays["action"])
    assert decoded.shape == frames.shape and decoded.dtype == np.uint8
    err = np.abs(decoded.astype(np.float64) - frames)
    psnr = 10 * np.log10(255**2 / (err**2).mean())
    # lossy (crf 20, 4:2:0 chroma) but close: measured mean error 1.1 levels, 44.5 dB; frames off by one in time
    # would give 5.4, swapped colour channels 27
    assert err.mean() < 2.5 and psnr > 35, (err.mean(), psnr)


def test_convert_calvin_through_the_cli(tmp_path, capsys):
    from tests.data_tools.test_convert_calvin import RECORDINGS, TEXTS, write_calvin

    src, out = tmp_path / "task_D_D" / "training", tmp_path / "out"
    arrays = write_calvin(src)
    assert dit_data(["convert", "calvin", str(src), "--out", str(out), "--no-progress", "--key", "mode=play",
                     "--key", "cameras=rgb_static", "--embodiment", "franka"]) == 0
    frames = sum(e - s + 1 for s, e in RECORDINGS)
    assert f"converted {len(RECORDINGS)} calvin episodes ({frames} frames)" in capsys.readouterr().out
    manifest, episodes = read_dataset(out)
    emb = manifest["embodiment"]
    assert emb["name"] == "franka" and [(c["name"], c["codec"]) for c in emb["cameras"]] == [("rgb_static", "h264")]
    assert list(episodes) == ["play__0000000_0000014", "play__0000015_0000029"]
    first = episodes["play__0000000_0000014"]
    np.testing.assert_array_equal(first["action"], arrays["rel_actions"][:15])
    assert first["frames"]["rgb_static"].shape == (15, 20, 20, 3)  # random pixels: h264 keeps only the shape
    assert TEXTS[0] in {s["instruction"] for s in first["meta"]["segments"]}
    with pytest.raises(SystemExit, match=r"^dit-data: error: unknown key role"):
        dit_data(["convert", "calvin", str(src), "--out", str(tmp_path / "o2"), "--key", "joints=x"])


def test_dit_eval_compile_flag_turns_on_compiled_inference(checkpoint):
    """`dit-eval --compile` loads the checkpoint with policy.compile_inference on (a state policy has no
    backbone to compile); without the flag both stay off."""
    from dit_policy.eval.cli import _load_policy, build_parser

    base = ["--checkpoint", str(checkpoint), "--device", "cpu"]
    on = _load_policy(build_parser().parse_args(base + ["--compile"]), None)
    off = _load_policy(build_parser().parse_args(base), None)
    assert on.cfg.compile_inference and not off.cfg.compile_inference
    assert on.vision is None and not on.training
