"""PushT benchmark: the DiT against MLP-BC on the same push-planner demos, steps and eval seeds. Prints JSON (and
writes it to --out).

    python benchmarks/pusht.py                                   # train + evaluate both (configs/pusht.yaml)
    python benchmarks/pusht.py --variants mlp_bc train.steps=1000
    python benchmarks/pusht.py --checkpoints dit=runs/pusht,mlp_bc=runs/pusht_mlp_bc   # evaluate existing runs

Per variant: success (max coverage >= 0.95 within 300 steps) with its Wilson 95% CI over --episodes unseen
reset seeds (eval seed --seed), the average of each episode's maximum coverage (and LeRobot's average max
reward), the routes of the successful rollouts (which side of the T the agent first pushed) and their
normalized entropy against the demos' (the manifest's), the training wall clock and samples/s (when trained
here: steps x batch / wall clock of `train`, data loading included), and the batch-1 chunk latency (median of
--latency-calls `predict_action_chunk` calls on one state, after 3 warm-up calls). Extra arguments are config
overrides for every variant; run dirs <run-root>/<prefix>_<variant> are replaced.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.multimodal import parse_checkpoints, resolve_checkpoint  # noqa: E402 - the same run/checkpoint rules

CONFIG = ROOT / "configs" / "pusht.yaml"
VARIANTS: dict[str, list[str]] = {"dit": [], "mlp_bc": ["policy.type=mlp_bc"]}


def batch1_latency(policy, calls: int) -> float:
    """Median seconds of one predict_action_chunk call on a single PushT state (its obs history repeated)."""
    import torch

    from dit_policy.envs import pusht_env as pe

    layout = pe.layout_of(policy.embodiment["name"]) if hasattr(policy, "embodiment") else pe.DEFAULT_LAYOUT
    env = pe.make_env()
    state = torch.from_numpy(pe.reset(env, pe.episode_seed("eval", 99, 0), layout))
    obs = {"state": state[None, None].repeat(1, policy.obs_horizon, 1)}  # (1, To, S)
    text = ["push the T into place"]
    times = []
    with torch.inference_mode():
        for k in range(calls + 3):
            t0 = time.perf_counter()
            policy.predict_action_chunk(obs, text)
            if k >= 3:
                times.append(time.perf_counter() - t0)
    return statistics.median(times)


def evaluate_checkpoint(ckpt: Path, args: argparse.Namespace) -> dict:
    from dit_policy.eval.suites import evaluate
    from dit_policy.models.policy import Policy

    policy = Policy.from_pretrained(ckpt)
    policy.eval()
    if args.action_exec is not None:
        policy.action_exec = args.action_exec  # replan every K actions (test-time; the checkpoint's otherwise)
    t0 = time.time()
    report = evaluate(policy, suite="pusht", episodes_per_task=args.episodes, seed=args.seed, workers=args.workers,
                      heldout=not args.no_heldout, progress=False, checkpoint=str(ckpt),
                      out_dir=(ckpt.parent.parent / f"eval_pusht_seed{args.seed}_ta{policy.action_exec}"
                               if ckpt.parent.name == "checkpoints" else None))
    extra = report["pusht"]
    return {
        "success": report["mean_success"], "ci95": report["ci95"],
        "avg_max_coverage": round(extra["main"]["avg_max_coverage"], 4),
        "avg_max_reward": round(extra["main"]["avg_max_reward"], 4),
        "heldout_success": (extra.get("heldout") or {}).get("success"),
        "routes_successful": {k: round(v, 3) for k, v in extra["routes"]["frequencies"].items()},
        "route_entropy": round(extra["routes"]["entropy"], 4),
        "routes_failed": {k: round(v, 3) for k, v in extra["routes"]["failed_frequencies"].items()},
        "batch1_chunk_latency_ms": round(1000 * batch1_latency(policy, args.latency_calls), 2),
        "action_exec": policy.action_exec,
        "eval_wall_s": round(time.time() - t0, 1),
    }


def demo_routes(ckpt: Path, data: str | None) -> dict:
    """The routes and entropy of the demos (the manifest's provenance) of `data` or the checkpoint's run."""
    from omegaconf import OmegaConf

    root = Path(data) if data else None
    if root is None:
        cfg_path = ckpt.parent.parent / "config.yaml"
        root = Path(OmegaConf.load(cfg_path).data.root) if cfg_path.is_file() else None
    manifest = root / "manifest.json" if root else None
    if manifest is None or not manifest.is_file():
        return {}
    prov = json.loads(manifest.read_text())["provenance"]
    return {"data": str(root), "routes": prov.get("routes"), "route_entropy": prov.get("route_entropy"),
            "episodes": prov.get("episodes"), "generation_s": prov.get("generation_s")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", default="dit,mlp_bc", help=f"comma-separated, of {list(VARIANTS)}")
    p.add_argument("--checkpoints", default=None, help="name=DIR,... evaluate existing runs instead of training")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes (default: 100)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default: 0)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--latency-calls", type=int, default=20)
    p.add_argument("--action-exec", type=int, default=None, help="replan every K actions (default: the checkpoint's)")
    p.add_argument("--no-heldout", action="store_true", help="skip the held-out paraphrase evaluation")
    p.add_argument("--data", default=None, help="the demos' dataset (default: the first run's data.root)")
    p.add_argument("--run-root", default="runs")
    p.add_argument("--prefix", default="bench_pusht")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("overrides", nargs="*", help="config overrides for every variant (key=value)")
    args = p.parse_args(argv)

    runs: dict[str, dict] = {}
    if args.checkpoints:
        for name, ckpt in parse_checkpoints(args.checkpoints).items():
            runs[name] = {"checkpoint": str(ckpt), "trained_here": False}
    else:
        from dit_policy.config import load_config
        from dit_policy.training.loop import train

        for name in args.variants.split(","):
            if name not in VARIANTS:
                raise SystemExit(f"error: unknown variant '{name}', expected some of {list(VARIANTS)}")
            overrides = ["logger=none", "eval.after_train=false", f"run_root={args.run_root}",
                         f"name={args.prefix}_{name}", *VARIANTS[name], *args.overrides]
            cfg = load_config(CONFIG, overrides)
            shutil.rmtree(cfg.run_dir, ignore_errors=True)
            t0 = time.time()
            summary = train(cfg)
            wall = time.time() - t0
            runs[name] = {"checkpoint": str(resolve_checkpoint(str(cfg.run_dir))), "trained_here": True,
                          "overrides": [*VARIANTS[name], *args.overrides], "steps": cfg.train.steps,
                          "batch_size": cfg.train.batch_size, "final_loss": summary["final_loss"],
                          "train_wall_s": round(wall, 1),
                          "samples_per_s": round(cfg.train.steps * cfg.train.batch_size / wall, 1)}
    demos = {}
    for run in runs.values():
        ckpt = Path(run["checkpoint"])
        demos = demos or demo_routes(ckpt, args.data)
        run.update(evaluate_checkpoint(ckpt, args))
    result = {"benchmark": "pusht", "eval_seed": args.seed, "episodes": args.episodes, "demos": demos, "runs": runs}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
