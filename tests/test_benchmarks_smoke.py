"""Smoke runs of benchmarks/*.py at their smallest settings: each one runs, exits 0 and prints its JSON with the
keys it documents, so a refactor cannot silently break a benchmark. The numbers themselves are not checked
(speed belongs to the benchmarks, and these runs are far too small to mean anything)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import DEBUG_TASKS, REPO

BENCHMARKS = sorted(p.name for p in (REPO / "benchmarks").glob("*.py"))


def _bench(script: str, *args: str) -> dict:
    """Run benchmarks/<script>; the JSON object it prints last on stdout (after any table or log lines)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "WANDB_MODE": "offline"}
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / script), *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    start = max(i for i, line in enumerate(lines) if line == "{")  # json.dumps(indent=...) of a dict
    return json.loads("\n".join(lines[start:]))


def _toy_camera_dataset(root: Path, task: str, key: str, episodes: int, length: int, state_dim: int) -> Path:
    """`episodes` random episodes (keys `key.format(i)`) of one 32 px png camera "corner2", for image benchmarks."""
    import numpy as np

    from data_tools.shards import Episode, write_dataset
    from dit_policy.data.codecs import encode_frames, file_name

    rng = np.random.default_rng(0)
    cam = {"name": "corner2", "height": 32, "width": 32, "codec": "png", "file": file_name("corner2", "png")}
    emb = {"name": "toy", "state_dim": state_dim, "action_dim": 2, "state_names": list("abcdefgh"[:state_dim]),
           "action_names": ["x", "y"], "fps": 10, "action_space": "joint", "cameras": [cam]}
    meta = {"dataset": "toy", "embodiment": "toy", "task": task, "fps": 10, "instruction": "go",
            "segments": [{"start": 0, "end": length, "instruction": "go"}]}
    eps = [Episode(key.format(i), meta, rng.normal(size=(length, state_dim)).astype(np.float32),
                   rng.uniform(-1, 1, (length, 2)).astype(np.float32),
                   {cam["file"]: encode_frames(rng.integers(0, 256, (length, 32, 32, 3), dtype=np.uint8), "png")})
           for i in range(episodes)]
    write_dataset(root, eps, embodiment=emb, dataset_name="toy", tasks=[task],
                  instructions={task: {"train": ["go"], "heldout": []}}, provenance={"generator": "test"})
    return root


def test_every_benchmark_has_a_smoke_test():
    tested = {name.removeprefix("test_").removesuffix("_benchmark") + ".py"
              for name in globals() if name.startswith("test_") and name.endswith("_benchmark")}
    assert tested == set(BENCHMARKS)


def test_codecs_benchmark():
    from benchmarks.codecs import SETTINGS

    out = _bench("codecs.py", "--tasks", "reach-v3", "--cameras", "corner2", "--size", "32", "--repeats", "1")
    assert (out["tasks"], out["cameras"], out["size"], out["raw_bytes_per_frame"]) == (
        ["reach-v3"], ["corner2"], 32, 32 * 32 * 3)
    assert len(out["episode_lengths"]) == 1 and out["render_fps_fast"] > 0 and out["render_fps_default"] > 0
    assert [r["codec"] for r in out["codecs"]] == [codec for codec, _ in SETTINGS]
    for row in out["codecs"]:
        assert {"bytes_per_frame", "decode_fps", "decode_fps_median", "encode_fps", "mean_abs_error",
                "psnr_db", "opts"} <= set(row), row
        if row["codec"] == "png":  # lossless: integer frames decode to the same integers
            assert row["mean_abs_error"] == 0 and row["psnr_db"] is None


def test_eval_cost_benchmark():
    out = _bench("eval_cost.py", "--task", "reach-v3", "--cameras", "corner,gripperPOV", "--sizes", "32",
                 "--steps", "10")
    assert [(r["cameras"], r["size"]) for r in out["rows"]] == [
        ([], None), (["corner"], 32), (["corner", "gripperPOV"], 32)]
    assert all(r["steps_per_s"] > 0 for r in out["rows"]) and "render_ms_per_camera" in out["rows"][1]


def test_goal_probe_benchmark(tmp_path):
    from data_tools.cli import main as dit_data

    _toy_camera_dataset(tmp_path / "toy", "reach-v3", "reach-v3__{:05d}", episodes=6, length=4, state_dim=4)
    assert dit_data(["embed", str(tmp_path / "toy"), "--config", str(REPO / "configs/debug.yaml"), "--no-progress",
                     "policy.vision.model=test_vit", "policy.vision.freeze=all", "policy.vision.cameras=[corner2]",
                     "policy.vision.image_size=32"]) == 0
    out = _bench("goal_probe.py", "--data", str(tmp_path / "toy"), "--tasks", "reach-v3", "--folds", "3",
                 "--lambdas", "1,10")
    row = out["tasks"]["reach-v3"]
    assert out["encoder"]["model"] == "test_vit" and row["episodes"] == 6 and set(row["probe_m"]) == {"1.0", "10.0"}
    assert row["mean_predictor_m"] > 0 and all(v > 0 for v in row["probe_m"].values())


def test_text_encoders_benchmark():
    out = _bench("text_encoders.py", "--encoders", "minilm,dit-policy-no-such-encoder", "--suites", "metaworld-mt10",
                 "--rephrase", "2", "--repeats", "1")
    row = out["encoders"]["minilm"]
    assert out["suites"] == ["metaworld-mt10"] and row["dim"] == 384 and row["encode_ms_per_instruction"] > 0
    probe = row["suites"]["metaworld-mt10"]
    assert probe["queries"] == 20 and probe["references"] == 30 and 0 <= probe["heldout_top1"] <= 1
    assert probe["with_rephrase"]["references"] > 30  # the rewrites widen the references
    assert "cannot load text encoder" in out["encoders"]["dit-policy-no-such-encoder"]["error"]


def test_convert_lerobot_benchmark():
    out = _bench("convert_lerobot.py", "--episodes", "4", "--frames", "5", "--repeats", "1", "--video",
                 "--size", "16", "--episodes-per-video", "2")
    assert (out["benchmark"], out["episodes"], out["frames"], out["state_dim"]) == ("convert_lerobot", 4, 20, 14)
    assert out["cameras"] == ["top 16x16 h264"] and out["repeats"] == 1 and out["shards"] >= 1
    for key in ("episodes_per_s", "frames_per_s", "episodes_per_s_streaming", "seconds_total_median",
                "seconds_open_and_check_median", "seconds_build_source", "source_bytes", "shard_bytes"):
        assert out[key] > 0, key


SPEED_TINY = ("--train-steps", "1", "--latency-calls", "1", "--warmup", "0", "--stream-batches", "2",
              "--matmul-size", "64", "--matmul-repeats", "1", "train.threads=1")


@pytest.mark.slow  # ~5-15 s: the frozen text encoder and the stream's timed batches
def test_speed_benchmark(debug_data):
    out = _bench("speed.py", "--config", "configs/debug.yaml", "--data", str(debug_data), *SPEED_TINY)
    assert (out["benchmark"], out["policy"], out["dit_size"], out["batch_size"]) == ("speed", "dit", "tiny", 16)
    for key in ("train_step_s_median", "train_steps_per_s", "train_samples_per_s", "predict_latency_ms_b1_median",
                "predict_latency_ms_b1_p90", "data_stream_samples_per_s", "data_over_train_ratio",
                "matmul_peak_gflops", "train_gflop_per_step", "train_mfu", "predict_gflop_per_chunk",
                "predict_mfu", "predict_latency_plain_ms_b1_median"):
        assert out[key] > 0, key
    assert out["cached_features"] is False and "rollout_latency_ms_b1_median" not in out  # state only
    params = out["params"]
    parts = ("trunk", "mlp_head", "adapters", "language_projection", "vision")
    assert params["total_trainable"] == sum(params[k] for k in parts) and params["text_encoder_frozen"] > 0


@pytest.mark.slow  # ~10-20 s: an image policy (timm test_vit) trained on cached features, rollout latency
def test_speed_cached_features_and_rollout(tmp_path):
    _toy_camera_dataset(tmp_path / "toy", "t", "ep__{}", episodes=3, length=6, state_dim=3)
    out = _bench("speed.py", "--config", "configs/debug.yaml", "--data", str(tmp_path / "toy"), *SPEED_TINY,
                 "--cached-features", "policy.vision.model=test_vit", "policy.vision.freeze=all",
                 "policy.vision.cameras=[corner2]", "policy.vision.image_size=32", "train.batch_size=4",
                 "data.augment.default.enabled=false")
    assert out["cached_features"] is True and out["vision_model"] == "test_vit"
    assert out["rollout_frames_encoded_per_call"] == 1.0  # the previous frame's features are reused
    for key in ("rollout_latency_ms_b1_median", "rollout_mfu", "floor_one_frame_backbone_ms", "floor_gflop",
                "train_mfu", "feature_bytes_per_frame_fp16"):
        assert out[key] > 0, key
    assert out["augmentation_bypasses_cache_in_training"] is False


@pytest.mark.slow  # generate -> train -> evaluate: the env workers' start-up dominates (~20-40 s)
def test_learning_mt10_benchmark(debug_data, tmp_path):
    result = tmp_path / "result.json"
    out = _bench("learning_mt10.py", "--config", "configs/debug.yaml", "--out", str(result),
                 f"data.root={debug_data}", "data.generate.enabled=false", f"run_root={tmp_path / 'runs'}",
                 "train.steps=2", "train.ckpt_every=2", "train.threads=1", "eval.after_train=true",
                 "eval.episodes_per_task=1", "eval.workers=1", f"eval.tasks=[{','.join(DEBUG_TASKS)}]",
                 "eval.max_steps=8")
    assert json.loads(result.read_text()) == out
    assert (out["benchmark"], out["policy"], out["steps"], out["data_generated"]) == ("learning_mt10", "dit", 2,
                                                                                        False)
    assert list(out["per_task"]) == DEBUG_TASKS and 0 <= out["mean_success"] <= 1 and len(out["ci95"]) == 2
    assert out["heldout_mean_success"] is not None and out["swap_still_does_scene_task"] is not None
    assert set(out["wall_s"]) == {"data", "train", "eval", "total"} and out["final_loss"] > 0
    assert Path(out["run_dir"]) == tmp_path / "runs" / "bench_dit"


@pytest.mark.slow  # three evaluations, each starting env workers (~40-80 s)
def test_finetune_new_robot_benchmark(debug_data, tmp_path):
    from data_tools.ogbench_gen import generate_ogbench
    from dit_policy.config import load_config
    from dit_policy.training.checkpoint import latest_checkpoint
    from dit_policy.training.loop import train

    pre = load_config(REPO / "configs" / "debug.yaml", [f"data.root={debug_data}", f"run_root={tmp_path / 'pre'}",
                                                         "data.generate.enabled=false", "train.steps=2",
                                                         "train.ckpt_every=2", "train.threads=1"])
    train(pre)
    scene = tmp_path / "scene"
    generate_ogbench(scene, episodes=1, workers=1, seed=0, subtasks_per_episode=1, progress=False)
    out = _bench("finetune_new_robot.py", "--pretrained", str(latest_checkpoint(pre.run_dir)), "--modes", "full",
                 "--steps", "1", "--no-scratch", "--scene-data", str(scene), "--episodes-per-task", "1",
                 "--workers", "1", "--no-chains", "--scene-tasks", "open_drawer", "--mt10-tasks", "reach-v3",
                 "--run-root", str(tmp_path / "runs"), "--prefix", "smoke", "train.batch_size=4",
                 "data.num_workers=0", "data.shuffle_buffer=50", "train.warmup_steps=1", "train.threads=1")
    assert json.loads((tmp_path / "runs" / "smoke_results.json").read_text()) == out
    assert (out["benchmark"], out["steps"], out["complete"], list(out["runs"])) == (
        "finetune_new_robot", 1, True, ["full"])
    assert out["scene_data"]["episodes"] == 1 and list(out["pretrained_mt10"]["per_task"]) == ["reach-v3"]
    full = out["runs"]["full"]
    assert full["mode"] == "full" and 0 < full["params"]["trainable"] <= full["params"]["total"]
    assert list(full["scene"]["per_task"]) == ["open_drawer"] and list(full["mt10"]["per_task"]) == ["reach-v3"]
    assert full["mt10_kept"] is None or full["mt10_kept"] >= 0  # None when the pretrained MT10 success is 0


@pytest.mark.slow  # two 2-step trainings besides the latency calls (~10 s)
def test_moe_benchmark(debug_data, tmp_path):
    out = _bench("moe.py", "all", "--config", "configs/debug.yaml", "--calls", "1", "--warmup", "0",
                 f"data.root={debug_data}", "data.generate.enabled=false", f"run_root={tmp_path}", "train.steps=2",
                 "train.ckpt_every=2", "train.threads=1")
    assert out["benchmark"] == "moe" and "policy.dit.moe.experts=4" in out["moe_overrides"]
    dense, moe = out["latency_batch1"]["dense"], out["latency_batch1"]["moe"]
    assert dense["ms"] > 0 and dense["params"]["trunk_active_per_token"] == dense["params"]["trunk_total"]
    assert moe["moe"]["router"] == "noise" and moe["ms_uncached"] > 0 and moe["ms_cached"] > 0
    assert moe["cache_speedup"] > 0 and moe["params"]["trunk_active_per_token"] < moe["params"]["trunk_total"]
    learned = out["learning"]
    assert set(learned) == {"dense", "moe"}  # no success figures: the debug config does not evaluate
    for name, run in learned.items():
        assert run["steps"] == 2 and run["final_loss"] > 0 and Path(run["run_dir"]) == tmp_path / f"bench_moe_{name}"
    usage = learned["moe"]["expert_usage"]
    assert usage["per_layer"] and all(len(layer["load"]) == 4 for layer in usage["per_layer"].values())
    assert "expert_usage" not in learned["dense"]


@pytest.mark.slow  # two trainings and two evaluations, each starting an env worker (~20 s)
def test_objectives_benchmark(debug_data, tmp_path):
    out = _bench("objectives.py", "--config", "configs/debug.yaml", "--objectives", "ddpm,flow", "--steps-list", "1",
                 "--tasks", "reach-v3", "--episodes-per-task", "1", "--latency-calls", "1", f"data.root={debug_data}",
                 "data.generate.enabled=false", f"run_root={tmp_path}", "train.steps=2", "train.ckpt_every=2",
                 "train.threads=1", "eval.workers=1")
    assert (out["benchmark"], out["steps_list"], out["tasks"]) == ("objectives", [1], ["reach-v3"])
    assert set(out["runs"]) == {"ddpm", "flow"} and out["runs"]["ddpm"]["flow"] is None
    assert out["runs"]["flow"]["flow"] is not None and all(r["steps"] == 2 for r in out["runs"].values())
    assert [(r["objective"], r["steps"], r["episodes"]) for r in out["table"]] == [("ddpm", 1, 1), ("flow", 1, 1)]
    for row in out["table"]:
        assert 0 <= row["success"] <= 1 and row["latency_ms_b1"] > 0 and list(row["per_task"]) == ["reach-v3"]


@pytest.mark.slow  # generates wall3 demos and rolls out four controllers per task (~5-10 s)
def test_multimodal_check_demos():
    out = _bench("multimodal.py", "--check-demos", "--demos-per-task", "2", "--episodes-per-task", "1",
                 "--workers", "1")
    assert (out["benchmark"], out["suite"], out["demo_data"]) == ("multimodal_check_demos", "metaworld-wall3",
                                                                  "temporary")
    assert set(out["demos_per_task"].values()) == {2} and 0 <= out["mean_demo_entropy"] <= 1
    for task, entry in out["per_task"].items():
        assert set(entry) == {"demos", "expert_per_mode", "mode_average", "metaworld_expert"}, task
        assert set(entry["expert_per_mode"]) == {"left", "right"} and entry["demos"]["episodes"] == 2


@pytest.mark.slow  # three variants trained and evaluated on wall3 (~15 s)
def test_multimodal_benchmark(tmp_path):
    out = _bench("multimodal.py", "--episodes-per-task", "1", "--workers", "1", "--no-heldout", "--run-root",
                 str(tmp_path / "runs"), f"data.root={tmp_path / 'wall3'}", "data.generate.episodes_per_task=2",
                 "data.generate.workers=1", "train.steps=2", "train.ckpt_every=2", "train.threads=1",
                 "train.batch_size=8", "data.num_workers=0", "data.shuffle_buffer=50", "policy.dit.size=tiny")
    assert (out["benchmark"], out["suite"], out["demo_data"]) == ("multimodal", "metaworld-wall3",
                                                                  str(tmp_path / "wall3"))
    assert list(out["runs"]) == ["mlp_bc", "dit_ddpm", "dit_flow"] and out["best_dit"] in ("dit_ddpm", "dit_flow")
    for name, run in out["runs"].items():
        assert run["trained_here"] and run["steps"] == 2 and "error" not in run, name
        assert 0 <= run["mean_success"] <= 1 and set(run["per_task"]) == set(out["demo_entropy"])
        assert {"rollout_entropy", "routes_successful", "routes_failed", "eval_wall_s"} <= set(run)


@pytest.mark.slow  # two 2-process trainings, DDP and FSDP (~30 s idle, start-up dominated); `single` is the
def test_scaling_benchmark(debug_data, tmp_path):  # same worker, started without accelerate launch
    out = _bench("scaling.py", "--sizes", "tiny", "--modes", "ddp,fsdp", "--steps", "3", "--warmup", "1",
                 "--work-dir", str(tmp_path), f"data.root={debug_data}", "data.generate.enabled=false",
                 "train.threads=1")
    assert (out["benchmark"], out["sizes"], out["modes"], out["steps"]) == ("scaling", ["tiny"], ["ddp", "fsdp"], 3)
    runs = out["runs"]["tiny"]
    assert [(runs[m]["processes"], runs[m]["distributed_type"]) for m in out["modes"]] == [(2, "MULTI_CPU"),
                                                                                        (2, "FSDP")]
    for mode, run in runs.items():
        assert run["samples_per_s"] > 0 and run["timed_steps"] == 1 and len(run["ranks"]) == run["processes"]
        assert all(r["peak_rss_with_checkpoint_mib"] >= r["peak_rss_mib"] >= r["rss_first_step_mib"] > 0
                   for r in run["ranks"]), mode
        assert run["trunk_params"] == runs["ddp"]["trunk_params"] > 0
    full = runs["ddp"]["ranks"][0]["local_params"]
    assert all(r["local_params"] == full for r in runs["ddp"]["ranks"])  # DDP replicas hold the whole model ...
    assert sum(r["local_params"] for r in runs["fsdp"]["ranks"]) == full  # ... FSDP ranks split it
    assert out["speedup_vs_single"] == {}  # no `single` run to compare with
    assert 0.4 < out["model_state_fsdp_over_ddp"]["tiny"] < 0.6 and out["peak_rss_fsdp_over_ddp"]["tiny"] > 0


@pytest.mark.slow  # ~15 tiny training processes (two of them 2-process DDP launches), ~3-6 min
def test_faults_benchmark(debug_data, tmp_path):
    from benchmarks.faults import FAULTS

    out = _bench("faults.py", "--kills", "1", "--data", str(debug_data), "--run-root", str(tmp_path))
    assert (out["benchmark"], out["steps"], out["ckpt_every"]) == ("faults", 6, 2)
    assert list(out["faults"]) == list(FAULTS) and [r["fault"] for r in out["table"]] == list(FAULTS)
    for row in out["table"]:
        assert {"injected", "survived", "steps_lost", "bit_identical"} <= set(row), row
        assert row["injected"] >= 1 and 0 <= row["survived"] <= row["injected"], row
    f = out["faults"]
    assert len(f["kill9"]["kills"]) == 1 and set(f["kill9"]["kills"][0]) >= {"point", "steps_lost", "killed"}
    assert {"never_chosen_as_last", "errors_one_line", "fallback_logged"} <= set(f["damaged"])
    assert set(f["corrupt"]["skipped_counted"]) == {"part", "global"} and "all_bad_source" in f["corrupt"]
    ceiling = f["corrupt"]["ceiling_0.05"]  # past data.max_corrupt_fraction the run stops, naming the shards
    assert ceiling["returncode"] != 0 and "max_corrupt_fraction=0.05" in ceiling["error"] and ".tar (" in ceiling["error"]
    for name in ("worker", "nan", "disk"):
        assert {"error", "checkpoints_left", "checkpoints_intact"} <= set(f[name]), name
    assert {"launch_returncode", "launch_ended_s", "error"} <= set(f["ddp_rank"])


def test_remote_stream_benchmark(debug_data):
    out = _bench("remote_stream.py", "--data", str(debug_data), "--passes", "1")
    assert {"local", "http", "http_cached", "http_vs_local"} <= set(out)
    assert out["http"][0]["windows_per_s"] > 0 and out["episodes"] == 6


def test_gpu_check_benchmark():
    out = _bench("gpu_check.py", "--cpu-smoke")
    assert out["smoke"] and out["fsdp1"] == {"skipped": "needs CUDA (FSDP2 on one GPU)"}
    for part in ("train_default", "train_wide"):
        assert out[part]["samples_per_s"] > 0 and 0 < out[part]["mfu"], out[part]
    assert out["train_wide"]["trunk_params"] > out["train_default"]["trunk_params"]
    assert out["latency"]["eager_ms"] > 0


def test_scene_diagnosis_benchmark(tmp_path):
    """Coverage, open-loop error and segment-start heading on a 2-episode scene dataset, with a tiny untrained
    policy (saved and loaded as a checkpoint), and the closed-loop figures copied from an eval report."""
    import torch

    from data_tools.ogbench_gen import generate_ogbench
    from dit_policy.config import DiTConfig, PolicyConfig
    from dit_policy.data.normalize import Normalizer
    from dit_policy.envs import ogbench_env as og
    from dit_policy.models.policy import Policy
    from tests.eval.test_eval_ogbench import _stats

    data = tmp_path / "scene"
    generate_ogbench(data, episodes=2, workers=1, seed=0, subtasks_per_episode=3, progress=False)
    stats = {"state": _stats(og.EMBODIMENT["state_dim"]), "action": _stats(og.EMBODIMENT["action_dim"])}
    torch.manual_seed(0)
    cfg = PolicyConfig(dit=DiTConfig(size="tiny"), obs_horizon=1, action_horizon=4, action_exec=2,
                       num_inference_steps=2)
    Policy(cfg, og.EMBODIMENT, Normalizer(og.EMBODIMENT["name"], stats, "mean_std", "min_max")).save_pretrained(
        tmp_path / "ckpt")
    report = {"per_task": {"open_drawer": 0.5}, "heldout": {"per_task": {"open_drawer": 0.25}},
              "calvin": {"num_chains": 2, "avg_len": 1.5, "avg_len_ci95": [0.0, 3.0], "success_at": {"1": 1.0},
                         "per_subtask": {"open_drawer": {"attempts": 2, "successes": 1, "rate": 0.5}}}}
    (tmp_path / "report.json").write_text(json.dumps(report))
    out = _bench("scene_diagnosis.py", "--data", str(data), "--heldout", str(data), "--checkpoint",
                 str(tmp_path / "ckpt"), "--stride", "16", "--threads", "1", "--eval", str(tmp_path / "report.json"))
    segments = sum(v["segments"] for v in out["coverage"].values())
    assert out["episodes"] == 2 and segments >= 2 and set(out["coverage"]) == set(og.SUBTASKS)
    ckpt = out["checkpoints"][str(tmp_path / "ckpt")]
    for t, v in ckpt["open_loop"].items():
        assert v["windows"] >= 1 and v["policy"] >= 0 and set(v["policy_per_dim"]) == set(og.ACTION_NAMES), t
        assert {"wrong_instruction", "mean_action"} <= set(v)
    assert out["closed_loop"]["open_drawer"] == {"isolation": 0.5, "isolation_heldout": 0.25,
                                                 "in_chains": {"rate": 0.5, "successes": 1, "attempts": 2}}
    assert out["closed_loop"]["_calvin"]["avg_len"] == 1.5


def test_pusht_benchmark(tmp_path):
    pytest.importorskip("gym_pusht")
    out = _bench("pusht.py", "--episodes", "1", "--latency-calls", "1", "--no-heldout", "--workers", "1",
                 "--run-root", str(tmp_path / "runs"), f"data.root={tmp_path / 'd'}", "data.generate.episodes=2",
                 "data.generate.workers=1", "train.steps=2", "train.batch_size=8", "train.ckpt_every=2",
                 "train.threads=1", "policy.dit.size=tiny", "data.num_workers=0", "data.shuffle_buffer=100",
                 "policy.num_inference_steps=2")
    assert (out["benchmark"], out["episodes"], out["demos"]["episodes"]) == ("pusht", 1, 2)
    assert set(out["runs"]) == {"dit", "mlp_bc"}
    for run in out["runs"].values():
        assert run["trained_here"] and run["steps"] == 2 and run["samples_per_s"] > 0
        assert 0.0 <= run["avg_max_coverage"] <= 1.0 and run["batch1_chunk_latency_ms"] > 0
        assert set(run["routes_successful"]) == {"left", "right", "none"}


def test_checkpoint_memory_benchmark(debug_data):
    out = _bench("checkpoint_memory.py", "--data", str(debug_data), "--width", "64", "--depth", "2")
    assert out["params"] > 0 and out["processes"] == 2
    for fmt in ("full", "sharded"):
        assert [r["rank"] for r in out[fmt]["ranks"]] == [0, 1], out[fmt]
        assert out[fmt]["train_state_mb"] > 0 and all(r["save_s"] > 0 for r in out[fmt]["ranks"])
