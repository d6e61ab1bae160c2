"""Every file in configs/ and launch/ is valid: each experiment config loads and trains one step with its data
and model shrunk by overrides (its own horizons, policy type, cameras, vision model and data mixture kept);
each launch/*.yaml is an accelerate config that `accelerate launch` accepts; launch/slurm.sh builds a valid
`accelerate launch` command line."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch
import yaml

from dit_policy.config import Config, load_config
from dit_policy.models.policy import Policy
from dit_policy.training.checkpoint import latest_checkpoint
from dit_policy.training.loop import train
from tests.conftest import REPO

pytestmark = pytest.mark.usefixtures("one_thread")
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))
LAUNCH = sorted((REPO / "launch").glob("*.yaml"))
RENDERED = {"metaworld_mt10_image.yaml", "metaworld_mt10_pixels.yaml", "libero_object.yaml",
            "libero_object_privileged.yaml", "libero_spatial.yaml", "libero_goal.yaml", "libero_10.yaml",
            "libero_4.yaml",
            "ogbench_scene_pixels.yaml"}  # generate camera / LIBERO demos first: slow
SAWYER, UR5E = "sawyer_metaworld", "ur5e_ogbench_scene"
# What every shrunk run changes: one step of 4 samples, a tiny trunk, a small shuffle buffer, no logger/eval.
SHRINK = ["logger=none", "eval.after_train=false", "train.steps=1", "train.ckpt_every=1", "train.warmup_steps=1",
          "train.batch_size=4", "train.threads=1", "data.shuffle_buffer=50", "policy.dit.size=tiny"]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_loads_and_validates(path: Path):
    cfg = load_config(path)
    assert isinstance(cfg, Config) and cfg.name == yaml.safe_load(path.read_text())["name"]
    assert cfg.logger in ("wandb", "none") and cfg.train.steps >= 1


@pytest.fixture(scope="module")
def scene_data(tmp_path_factory) -> Path:
    """One OGBench scene play episode of one subtask (the UR5e's data for the mixture and fine-tune configs)."""
    from data_tools.ogbench_gen import generate_ogbench

    out = tmp_path_factory.mktemp("scene") / "scene_tiny"
    generate_ogbench(out, episodes=1, workers=1, seed=0, subtasks_per_episode=1, progress=False)
    return out


@pytest.fixture(scope="module")
def mt10_checkpoint(debug_data, tmp_path_factory) -> Path:
    """configs/default.yaml shrunk to 1 step: the pretrained checkpoint the fine-tune configs start from."""
    root = tmp_path_factory.mktemp("pre")
    cfg = load_config(REPO / "configs" / "default.yaml", [*SHRINK, f"data.root={debug_data}",
                                                          "data.generate.enabled=false", f"run_root={root}"])
    train(cfg)
    return latest_checkpoint(cfg.run_dir)


def _recipe(name: str, request, tmp_path: Path) -> tuple[list[str], list[str]]:
    """(overrides pointing `name` at tiny data, the robots its checkpoint must serve)."""
    fx = request.getfixturevalue
    if name in ("debug.yaml", "default.yaml"):
        return [f"data.root={fx('debug_data')}", "data.generate.enabled=false"], [SAWYER]
    if name == "metaworld_mt10_image.yaml":  # its own generate block (both cameras, h264), 1 small episode
        return [f"data.root={tmp_path / 'mt10_img'}", "data.generate.episodes_per_task=1",
                "data.generate.tasks=[reach-v3]", "data.generate.workers=1", "data.generate.image_size=32",
                "policy.vision.image_size=32"], [SAWYER]
    if name == "metaworld_mt10_pixels.yaml":  # cameras + proprio (state_layout proprio), 1 small episode
        return [f"data.root={tmp_path / 'mt10_pix'}", "data.generate.episodes_per_task=1",
                "data.generate.tasks=[reach-v3]", "data.generate.workers=1", "data.generate.image_size=32",
                "policy.vision.image_size=32"], ["sawyer_metaworld_proprio"]
    if name == "multimodal.yaml":  # its own generate block (suite wall3), 2 demos of one wall task
        return [f"data.root={tmp_path / 'wall3'}", "data.generate.episodes_per_task=2",
                "data.generate.tasks=[reach-wall-v3]", "data.generate.workers=1"], [SAWYER]
    if name == "metaworld_mt50.yaml":  # its own generate block (suite mt50), 1 demo of one non-MT10 task
        return [f"data.root={tmp_path / 'mt50'}", "data.generate.episodes_per_task=1",
                "data.generate.tasks=[assembly-v3]", "data.generate.workers=1"], [SAWYER]
    if name == "ogbench_scene.yaml":  # its own generate block (source ogbench), 1 episode of 1 subtask
        return [f"data.root={tmp_path / 'scene'}", "data.generate.episodes=1",
                "data.generate.options.subtasks_per_episode=1", "data.generate.workers=1"], [UR5E]
    if name == "ogbench_scene_pixels.yaml":  # front camera + proprio, 1 episode of 1 subtask at 32 px
        return [f"data.root={tmp_path / 'scene_pix'}", "data.generate.episodes=1",
                "data.generate.options.subtasks_per_episode=1", "data.generate.workers=1",
                "data.generate.image_size=32", "policy.vision.image_size=32"], ["ur5e_ogbench_scene_proprio"]
    if name in ("libero_object.yaml", "libero_object_privileged.yaml", "libero_spatial.yaml"):  # 1 demo
        pytest.importorskip("libero", reason="needs pip install -e '.[libero]'")
        from dit_policy.eval.suites import get_suite

        first = get_suite("libero-spatial" if "spatial" in name else "libero-object").tasks()[0]
        return [f"data.root={tmp_path / 'libero'}", "data.generate.episodes_per_task=1",
                f"data.generate.tasks=[{first}]", "data.generate.workers=1"], \
            ["panda_libero_privileged" if "privileged" in name else "panda_libero_scene"]
    if name in ("libero_goal.yaml", "libero_10.yaml"):  # 1 demo of one task (the expert's plan of skills)
        pytest.importorskip("libero", reason="needs pip install -e '.[libero]'")
        from dit_policy.eval.suites import get_suite

        task = get_suite("libero-goal").tasks()[0] if "goal" in name else get_suite("libero-10").tasks()[2]
        return [f"data.root={tmp_path / 'libero'}", "data.generate.episodes_per_task=1",
                f"data.generate.tasks=[{task}]", "data.generate.workers=1"], ["panda_libero_scene"]
    if name == "libero_4.yaml":  # its four sources: here two tiny datasets of one suite each
        pytest.importorskip("libero", reason="needs pip install -e '.[libero]'")
        from data_tools.libero_gen import generate_libero
        from dit_policy.eval.suites import get_suite

        for suite in ("libero-goal", "libero-spatial"):
            generate_libero(tmp_path / suite, suite=suite, episodes_per_task=1, tasks=[get_suite(suite).tasks()[0]],
                            state="scene", progress=False)
        return [f"data.sources=[{{path: {tmp_path / 'libero-goal'}, weight: 1.0}}, "
                f"{{path: {tmp_path / 'libero-spatial'}, weight: 1.0}}]"], ["panda_libero_scene"]
    if name == "pusht.yaml":  # its own generate block (source pusht), 2 demos
        pytest.importorskip("gym_pusht", reason="needs pip install -e '.[pusht]'")
        return [f"data.root={tmp_path / 'pusht'}", "data.generate.episodes=2", "data.generate.workers=1"], \
            ["pusht_keypoints"]
    if name == "mix_metaworld_ogbench.yaml":
        return [f"data.sources=[{{path: {fx('debug_data')}, weight: 1.0}}, {{path: {fx('scene_data')}, "
                f"weight: 1.0}}]"], [SAWYER, UR5E]
    if name == "finetune_new_robot.yaml":
        return [f"init_from={fx('mt10_checkpoint')}", f"data.root={fx('scene_data')}"], [SAWYER, UR5E]
    if name == "finetune_new_robot_cotrain.yaml":
        scene = fx("scene_data")
        return [f"init_from={fx('mt10_checkpoint')}", f"data.root={scene}",
                f"data.sources=[{{path: {scene}, weight: 0.75}}, {{path: {fx('debug_data')}, weight: 0.25}}]"], \
            [SAWYER, UR5E]
    raise AssertionError(f"configs/{name} has no shrink recipe in {__file__}: add one so it is run")


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v}
    return out


def _shrunk_config(path: Path, request, tmp_path: Path):
    overrides, robots = _recipe(path.name, request, tmp_path)
    return load_config(path, [*SHRINK, *overrides, f"run_root={tmp_path / 'runs'}"]), overrides, robots


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in RENDERED else p
                                  for p in CONFIGS], ids=lambda p: p.name)
def test_config_trains_one_step_shrunk(path: Path, request, tmp_path):
    cfg, overrides, robots = _shrunk_config(path, request, tmp_path)
    summary = train(cfg)
    assert summary["end_step"] == 1 and math.isfinite(summary["final_loss"])
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert policy.embodiment_names == robots
    # the config's own policy settings (all but what the shrink overrode) are what the checkpoint holds
    changed = {o.split("=", 1)[0] for o in [*SHRINK, *overrides]}
    own = {k: v for k, v in _flat(yaml.safe_load(path.read_text()).get("policy", {})).items()
           if f"policy.{k}" not in changed}
    held = _flat(asdict(policy.cfg))
    assert {k: held[k] for k in own} == own
    for robot in robots:
        spec = policy.embodiments[robot]
        obs = {"state": torch.zeros(1, policy.obs_horizon, int(spec["state_dim"]))}
        policy.select_embodiment(robot)
        if policy.cameras:
            size = policy.image_size
            obs["images"] = {c: torch.zeros(1, policy.obs_horizon, 3, size, size, dtype=torch.uint8)
                             for c in policy.cameras}
        chunk = policy.predict_action_chunk(obs, ["open the drawer"], embodiment=robot)
        assert chunk.shape == (1, policy.action_horizon, int(spec["action_dim"])) and torch.isfinite(chunk).all()
    if path.name == "metaworld_mt10_pixels.yaml":  # proprio states only: no object or goal dims
        manifest = json.loads((Path(cfg.data.root) / "manifest.json").read_text())
        assert manifest["embodiment"]["state_dim"] == 8 and policy.cameras == ["corner", "gripperPOV"]
    if path.name == "metaworld_mt10_image.yaml":  # the generated demos hold the config's cameras and codec
        manifest = json.loads((Path(cfg.data.root) / "manifest.json").read_text())
        assert [(c["name"], c["codec"], c["height"]) for c in manifest["embodiment"]["cameras"]] == [
            ("corner2", "h264", 32), ("gripperPOV", "h264", 32)]
        assert policy.cameras == ["corner2", "gripperPOV"]


# ---- launch/ --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", LAUNCH, ids=lambda p: p.name)
def test_launch_config_is_what_accelerate_launch_accepts(path: Path):
    from accelerate.commands.config.config_args import load_config_from_file
    from accelerate.commands.launch import _validate_launch_command, launch_command_parser

    raw = yaml.safe_load(path.read_text())
    cluster = load_config_from_file(str(path))  # unknown keys and bad enum values raise here
    assert cluster.num_processes >= 1 and cluster.num_machines >= 1 and cluster.mixed_precision in (
        "no", "bf16", "fp16")
    # topology only: hyper-parameters live in configs/ (STYLE.md 9)
    assert not set(raw) & {"lr", "batch_size", "steps", "train", "policy", "data"}
    parser = launch_command_parser()
    known = {a.dest for a in parser._actions}
    assert set(cluster.fsdp_config) <= known, f"fsdp keys accelerate launch does not know: {cluster.fsdp_config}"
    args, _, _ = _validate_launch_command(parser.parse_args(["--config_file", str(path), "train.py"]))
    assert args.num_processes == raw["num_processes"] and args.num_machines == raw["num_machines"]
    assert args.mixed_precision == raw["mixed_precision"]
    kind = raw["distributed_type"]
    assert (args.multi_gpu, args.use_fsdp) == (kind == "MULTI_GPU", kind == "FSDP")
    if kind == "FSDP":  # the class it wraps exists in the trunk
        from dit_policy.models import dit

        for cls in cluster.fsdp_config["fsdp_transformer_layer_cls_to_wrap"].split(","):
            assert isinstance(getattr(dit, cls, None), type) and issubclass(getattr(dit, cls), torch.nn.Module)


def test_slurm_script_builds_a_valid_accelerate_command(tmp_path):
    script = REPO / "launch" / "slurm.sh"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    # Stub scontrol / srun / accelerate: srun runs its command once as node 1; accelerate parses its argv with
    # accelerate's own launch parser, merges the --config_file as `accelerate launch` does, and prints what it
    # would launch.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    # scontrol writes its hosts in two writes, as a long list does: under `set -o pipefail` a reader that stops
    # at the first line (head -n 1) kills it with SIGPIPE, and the job dies before launching
    (bin_dir / "scontrol").write_text("#!/usr/bin/env bash\necho node-a\nsleep 0.2\necho node-b\n")
    (bin_dir / "srun").write_text('#!/usr/bin/env bash\nSLURM_NODEID=1 exec "$@"\n')
    (bin_dir / "accelerate").write_text(
        f"#!{sys.executable}\nimport json, sys\n"
        "from accelerate.commands.launch import _validate_launch_command, launch_command_parser\n"
        "assert sys.argv[1] == 'launch'\n"
        "args, _, _ = _validate_launch_command(launch_command_parser().parse_args(sys.argv[2:]))\n"
        "print(json.dumps({k: v for k, v in vars(args).items() if k in ('multi_gpu', 'num_machines', "
        "'num_processes', 'machine_rank', 'main_process_ip', 'main_process_port', 'rdzv_backend', "
        "'mixed_precision', 'training_script', 'training_script_args')}))\n")
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_JOB_NODELIST": "node-[a-b]",
           "SLURM_NNODES": "2", "GPUS_PER_NODE": "4"}
    proc = subprocess.run(["bash", str(script), "--config", "configs/default.yaml", "train.steps=10"], env=env,
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    launched = json.loads(proc.stdout)
    assert launched == {"multi_gpu": True, "num_machines": 2, "num_processes": 8, "machine_rank": 1,
                        "main_process_ip": "node-a", "main_process_port": 29500, "rdzv_backend": "static",
                        "mixed_precision": "bf16", "training_script": "train.py",
                        "training_script_args": ["--config", "configs/default.yaml", "train.steps=10"]}
