"""Fine-tuning benchmark: a MetaWorld MT10 policy learns a new robot (OGBench scene, UR5e) from ~10 demos per
subtask; compared with training from scratch on the same data and steps. Prints JSON (and writes it to a file).

    python benchmarks/finetune_new_robot.py                                   # adapters_and_head and full
    python benchmarks/finetune_new_robot.py --modes adapters,adapters_and_head,lora,full --steps 2000
    python benchmarks/finetune_new_robot.py --pretrained runs/X/checkpoints/last train.batch_size=128
    python benchmarks/finetune_new_robot.py --modes full --cotrain 0.25        # + full with MT10 replayed

1. pretrained: --pretrained PATH, else runs/mt10_default/checkpoints/last if present, else train
   configs/default.yaml (--pretrain-override key=value to change it) into <run-root>/<prefix>_pretrain.
2. for each mode: configs/finetune_new_robot.yaml from the pretrained checkpoint on --scene-data (generated with
   --scene-episodes play episodes of 4 subtasks if absent: 30 ~ 10 demos per subtask), --steps steps.
3. scratch: the same config, data and steps without init_from (the policy settings are the pretrained ones).
Every run is evaluated on ogbench-scene with the same seed and episodes; the pretrained checkpoint and every
fine-tuned one on metaworld-mt10 too, to show how much old-robot success each mode kept. Extra arguments are
config overrides applied to every fine-tune and scratch run. Run dirs <run-root>/<prefix>_<mode> are replaced.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dit_policy.config import FINETUNE_MODES, load_config  # noqa: E402
from dit_policy.envs.metaworld_env import EMBODIMENT as SAWYER  # noqa: E402
from dit_policy.eval.suites import evaluate  # noqa: E402
from dit_policy.models.finetune import REPORT_NAME, count_params  # noqa: E402
from dit_policy.models.policy import Policy  # noqa: E402
from dit_policy.training.checkpoint import latest_checkpoint  # noqa: E402
from dit_policy.training.loop import train  # noqa: E402

FT_CONFIG = ROOT / "configs" / "finetune_new_robot.yaml"
DEFAULT_PRETRAINED = Path("runs/mt10_default/checkpoints/last")


def policy_overrides(ckpt: Path) -> list[str]:
    """The checkpoint's shape-deciding policy settings as overrides (fine-tune and scratch use the same)."""
    p = yaml.safe_load((ckpt / "config.yaml").read_text())["policy"]
    keys = ["type", "obs_horizon", "action_horizon", "action_exec", "text_encoder", "max_tokens"]
    out = [f"policy.{k}={p[k]}" for k in keys]
    out += [f"policy.dit.{k}={'null' if p['dit'][k] is None else p['dit'][k]}"
            for k in ("size", "width", "depth", "heads", "mlp_ratio")]
    return out + [f"policy.mlp_hidden={p['mlp_hidden']}", f"policy.mlp_layers={p['mlp_layers']}"]


def pretrained_checkpoint(args) -> tuple[Path, bool]:
    if args.pretrained:
        if not (Path(args.pretrained) / "config.yaml").is_file():
            raise SystemExit(f"error: --pretrained {args.pretrained} is not a checkpoint dir (no config.yaml)")
        return Path(args.pretrained), False
    if (DEFAULT_PRETRAINED / "model.safetensors").is_file():
        return DEFAULT_PRETRAINED, False
    cfg = load_config(ROOT / "configs" / "default.yaml", ["logger=none", "eval.after_train=false",
                                                          f"run_root={args.run_root}", f"name={args.prefix}_pretrain",
                                                          *args.pretrain_override])
    shutil.rmtree(cfg.run_dir, ignore_errors=True)
    train(cfg)
    return latest_checkpoint(cfg.run_dir), True


def summarize(report: dict) -> dict:
    out = {k: report.get(k) for k in ("mean_success", "ci95", "per_task", "num_episodes")}
    out["heldout_mean_success"] = (report.get("heldout") or {}).get("mean_success")
    chains = report.get("chains")
    if chains:
        out["chains"] = {"avg_len": chains.get("avg_len"), "success": chains.get("success")}
    return out


def eval_suite(policy: Policy, suite: str, args, out_dir: Path, embodiment: str | None = None) -> dict:
    if embodiment is not None:
        policy.select_embodiment(embodiment)
    tasks = args.scene_tasks if suite == "ogbench-scene" else args.mt10_tasks
    kw = {"chains": not args.no_chains} if suite == "ogbench-scene" else {"swap": False}
    t0 = time.time()
    report = evaluate(policy, suite=suite, episodes_per_task=args.episodes_per_task, seed=args.eval_seed,
                      out_dir=out_dir, workers=args.workers, heldout=args.heldout, tasks=tasks or None,
                      progress=False, **kw)
    return {**summarize(report), "wall_s": round(time.time() - t0, 1)}


def run(args, name: str, overrides: list[str], pretrained_mt10: dict | None) -> dict:
    base = ["logger=none", "eval.after_train=false", f"run_root={args.run_root}", f"name={name}",
            f"train.steps={args.steps}", f"data.root={args.scene_data}",
            f"data.generate.episodes={args.scene_episodes}"]
    cfg = load_config(FT_CONFIG, base + overrides + args.overrides)
    shutil.rmtree(cfg.run_dir, ignore_errors=True)
    summary = train(cfg)
    ckpt = latest_checkpoint(cfg.run_dir)
    policy = Policy.from_pretrained(ckpt)
    init = cfg.run_dir / REPORT_NAME
    if init.is_file():
        trainable = json.loads(init.read_text())["trainable"]
        params = {"trainable": trainable["params"], "total": trainable["total"]}
    else:
        params = dict(zip(("trainable", "total"), count_params(policy)))
    out = {"mode": cfg.finetune.mode if cfg.init_from else "scratch", "params": params,
           "final_loss": summary["final_loss"], "train_wall_s": summary["wall_s"], "checkpoint": str(ckpt),
           "scene": eval_suite(policy, "ogbench-scene", args, cfg.run_dir / "eval_scene")}
    if pretrained_mt10 is not None and SAWYER["name"] in policy.embodiment_names:
        mt10 = eval_suite(policy, "metaworld-mt10", args, cfg.run_dir / "eval_mt10", SAWYER["name"])
        before = pretrained_mt10["mean_success"]
        out["mt10"] = mt10
        out["mt10_kept"] = round(mt10["mean_success"] / before, 3) if before else None
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pretrained", default=None, help=f"MT10 checkpoint (default: {DEFAULT_PRETRAINED})")
    parser.add_argument("--pretrain-override", action="append", default=[], help="key=value for step 1")
    parser.add_argument("--modes", default="adapters_and_head,full", help="comma-separated finetune modes")
    parser.add_argument("--steps", type=int, default=1000, help="fine-tune (and scratch) steps")
    parser.add_argument("--no-scratch", action="store_true", help="skip the from-scratch baseline")
    parser.add_argument("--cotrain", type=float, default=0.0,
                        help="also run each mode co-trained (<mode>+cotrain): this fraction of every batch "
                             "replays --cotrain-data, the pretrained robot's demos (e.g. 0.25)")
    parser.add_argument("--cotrain-data", default="data/mt10", help="the replayed dataset of --cotrain")
    parser.add_argument("--scene-data", default="data/scene_small")
    parser.add_argument("--scene-episodes", type=int, default=30, help="play episodes if the data is generated")
    parser.add_argument("--episodes-per-task", type=int, default=10, help="eval episodes per task (both suites)")
    parser.add_argument("--eval-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="eval env workers")
    parser.add_argument("--heldout", action="store_true", help="also evaluate held-out paraphrases")
    parser.add_argument("--no-chains", action="store_true", help="skip the ogbench-scene instruction chains")
    parser.add_argument("--scene-tasks", nargs="*", default=None, help="a subset of the scene subtasks")
    parser.add_argument("--mt10-tasks", nargs="*", default=None, help="a subset of the MT10 tasks")
    parser.add_argument("--run-root", default="runs")
    parser.add_argument("--prefix", default="bench_ft")
    parser.add_argument("--out", default=None, help="JSON file (default: <run-root>/<prefix>_results.json)")
    parser.add_argument("overrides", nargs="*", help="config overrides of every fine-tune / scratch run")
    args = parser.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in FINETUNE_MODES]
    if bad:
        parser.error(f"--modes: unknown {bad}, expected some of {list(FINETUNE_MODES)}")
    if not 0 <= args.cotrain < 1:
        parser.error(f"--cotrain must be in [0, 1), got {args.cotrain}")
    if args.cotrain > 0 and not (Path(args.cotrain_data) / "manifest.json").is_file():
        parser.error(f"--cotrain-data {args.cotrain_data} is not a dataset (no manifest.json)")

    t0 = time.time()
    pretrained, trained_here = pretrained_checkpoint(args)
    pol = policy_overrides(pretrained)
    base_policy = Policy.from_pretrained(pretrained)
    pretrained_mt10 = eval_suite(base_policy, "metaworld-mt10", args, Path(args.run_root) / f"{args.prefix}_eval_mt10")
    del base_policy
    manifest_path = Path(args.scene_data) / "manifest.json"
    out = Path(args.out) if args.out else Path(args.run_root) / f"{args.prefix}_results.json"
    runs: dict = {}

    def save() -> dict:  # after every run, so a cut-off benchmark keeps what it measured
        manifest = json.loads(manifest_path.read_text())  # the first run generates the data if absent
        prov = manifest.get("provenance", {})
        attempts, failures = prov.get("subtask_attempts", {}), prov.get("subtask_failures", {})
        result = {
            "benchmark": "finetune_new_robot",
            "pretrained": str(pretrained), "pretrained_trained_here": trained_here,
            "steps": args.steps, "overrides": args.overrides,
            "scene_data": {"path": args.scene_data, "episodes": manifest["num_episodes"],
                           "frames": manifest["num_frames"],
                           "demos_per_subtask": {k: v - failures.get(k, 0) for k, v in attempts.items()}},
            "eval": {"episodes_per_task": args.episodes_per_task, "seed": args.eval_seed, "heldout": args.heldout,
                     "chains": not args.no_chains, "scene_tasks": args.scene_tasks, "mt10_tasks": args.mt10_tasks},
            "pretrained_mt10": pretrained_mt10,
            "runs": runs,
            "cotrain": {"fraction": args.cotrain, "data": args.cotrain_data} if args.cotrain > 0 else None,
            "complete": len(runs) == len(modes) * (1 + (args.cotrain > 0)) + (not args.no_scratch),
            "wall_s": round(time.time() - t0, 1),
        }
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))
        return result

    # the baseline first: every fine-tuned number is read against it
    if not args.no_scratch:
        runs["scratch"] = run(args, f"{args.prefix}_scratch", ["init_from=''", "finetune.mode=full", *pol], None)
        save()
    for mode in modes:
        init = [f"init_from={pretrained}", f"finetune.mode={mode}", *pol]
        runs[mode] = run(args, f"{args.prefix}_{mode}", init, pretrained_mt10)
        save()
        if args.cotrain > 0:  # the same fine-tune, with the old robot's demos replayed in every batch
            sources = (f"data.sources=[{{path: {args.scene_data}, weight: {1 - args.cotrain}}}, "
                       f"{{path: {args.cotrain_data}, weight: {args.cotrain}}}]")
            runs[f"{mode}+cotrain"] = run(args, f"{args.prefix}_{mode}_cotrain", [*init, sources], pretrained_mt10)
            save()
    print(json.dumps(save(), indent=1))

if __name__ == "__main__":
    main()
