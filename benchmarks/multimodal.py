"""Multimodal benchmark on MetaWorld wall3: MLP-BC against DiT-DDPM against DiT-flow, plus a check that the
demos really are multimodal. Prints JSON (and writes it to --out).

    python benchmarks/multimodal.py --check-demos                 # multimodality of the demos (minutes)
    python benchmarks/multimodal.py                               # train + evaluate the three variants
    python benchmarks/multimodal.py --variants mlp_bc,dit_ddpm train.steps=500
    python benchmarks/multimodal.py --checkpoints mlp_bc=runs/a/checkpoints/last,dit_ddpm=runs/b

--check-demos (no training): per task,
  - demos: --demos-per-task demos generated with the two-route experts (into a temporary dir, or read from
    --data if it holds a dataset), read back from the shards: the routes in meta.json, their normalized
    entropy H / log 2, and whether `classify_route` on the states agrees with each recorded route;
  - the expert of each route alone, --episodes-per-task rollouts on eval scenes: success, steps, route;
  - the "mode-average" controller (the mean of both routes' actions from the same state): success, routes;
  - MetaWorld's own scripted expert (one fixed route) for reference.
Training (the default): each variant trains on configs/multimodal.yaml (data generated if absent) with the
same data, steps and seed, and its final EMA checkpoint is evaluated on metaworld-wall3 with the same eval
seed and --episodes-per-task episodes per task: mean and per-task success, the route frequencies and
normalized entropy of the successful rollouts against the demos', and the routes of the failed ones (how
MLP-BC fails: "none" = stuck in front of the wall). Extra arguments are config overrides for every variant.
Run dirs <run-root>/<prefix>_<variant> are replaced. `--checkpoints name=DIR,...` evaluates existing runs
(a checkpoint dir or a run dir) instead of training.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dit_policy.envs import metaworld_env as mw  # noqa: E402
from dit_policy.envs import metaworld_wall as wall  # noqa: E402

CONFIG = ROOT / "configs" / "multimodal.yaml"
SUITE = "metaworld-wall3"
# variant -> its overrides of configs/multimodal.yaml (DDPM is the default objective; policy.objective=flow is
# the flow-matching switch)
VARIANTS: dict[str, list[str]] = {
    "mlp_bc": ["policy.type=mlp_bc"],
    "dit_ddpm": [],
    "dit_flow": ["policy.objective=flow"],
}


# ---------------------------------------------------------------------------------------------- demo check
def _controller(task: str, kind: str):
    if kind in wall.MODES:
        return wall.WallExpert(task, kind)
    if kind == "mode_average":
        return wall.ModeAverageExpert(task)
    import metaworld.policies as policies  # "stock": MetaWorld's own expert

    return getattr(policies, "Sawyer" + "".join(w.capitalize() for w in task[:-3].split("-")) + "V3Policy")()


def _rollouts(work: tuple[str, str, int, int]) -> dict:
    """Roll `kind`'s controller out of n eval scenes of `task`: success, steps, route per episode."""
    task, kind, n, seed = work
    env, ctrl = mw.make_env(task), _controller(task, kind)
    out: dict = {"success": [], "steps": [], "route": []}
    for i in range(n):
        ok, steps, route = mw.route_rollout(env, task, ctrl, mw.episode_seed("eval", seed, task, i))
        out["success"].append(ok)
        out["steps"].append(steps)
        out["route"].append(route)
    return {"task": task, "kind": kind, **out}


def _summary(r: dict) -> dict:
    steps = [s for s, ok in zip(r["steps"], r["success"]) if ok]
    return {
        "success": float(np.mean(r["success"])),
        "episodes": len(r["success"]),
        "steps_mean": round(float(np.mean(steps)), 1) if steps else None,
        "steps_p95": int(np.percentile(steps, 95)) if steps else None,
        "steps_max": max(steps) if steps else None,
        "routes": {k: v for k, v in wall.mode_frequencies(r["route"]).items() if v > 0},
    }


def demo_modes(root: Path) -> dict:
    """Per task: routes recorded in the demos' meta.json, their normalized entropy, classifier agreement."""
    from data_tools.shards import read_dataset

    manifest, episodes = read_dataset(root)
    out = {}
    for task in manifest["tasks"]:
        eps = [e for e in episodes.values() if e["meta"]["task"] == task]
        modes = [e["meta"]["mode"] for e in eps]
        agree = [wall.classify_route(e["state"][:, :3]) == e["meta"]["mode"] for e in eps]
        out[task] = {
            "episodes": len(eps),
            "modes": {m: modes.count(m) for m in wall.MODES},
            "entropy": round(wall.normalized_entropy(modes), 4),
            "classifier_agrees": float(np.mean(agree)),
            "failed_per_mode": manifest["provenance"]["failed_episodes_per_mode"][task],
            "mode_mismatch_dropped": manifest["provenance"]["mode_mismatch"][task],
        }
    return out


def check_demos(args: argparse.Namespace) -> dict:
    from data_tools.metaworld_gen import generate_metaworld
    from data_tools.shards import worker_pool

    t0 = time.time()
    tmp = None
    root = Path(args.data) if args.data else None
    if root is None or not (root / "manifest.json").is_file():
        root = root or Path(tempfile.mkdtemp(prefix="wall3_demos_"))
        tmp = root if not args.data else None
        generate_metaworld(root, suite="wall3", episodes_per_task=args.demos_per_task, workers=args.workers,
                           seed=args.demo_seed, progress=False, overwrite=True)
    demos = demo_modes(root)
    t_demos = time.time() - t0
    kinds = [*wall.MODES, "mode_average", "stock"]
    work = [(t, k, args.episodes_per_task, args.seed) for t in wall.WALL_TASKS for k in kinds]
    with worker_pool(args.workers, ["metaworld", "metaworld.policies"]) as pool:
        results = pool.map(_rollouts, work)
    by = {(r["task"], r["kind"]): r for r in results}
    per_task = {}
    for task in wall.WALL_TASKS:
        per_task[task] = {
            "demos": demos[task],
            "expert_per_mode": {m: _summary(by[(task, m)]) for m in wall.MODES},
            "mode_average": _summary(by[(task, "mode_average")]),
            "metaworld_expert": _summary(by[(task, "stock")]),
        }
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    mean = lambda xs: float(np.mean(list(xs)))  # noqa: E731
    return {
        "benchmark": "multimodal_check_demos",
        "suite": SUITE,
        "demos_per_task": {t: v["demos"]["episodes"] for t, v in per_task.items()},
        "demo_data": str(args.data) if args.data else "temporary",
        "eval_seed": args.seed,
        "episodes_per_task": args.episodes_per_task,
        "mean_demo_entropy": mean(v["demos"]["entropy"] for v in per_task.values()),
        "min_demo_entropy": min(v["demos"]["entropy"] for v in per_task.values()),
        "mean_expert_success": mean(s["success"] for v in per_task.values()
                                    for s in v["expert_per_mode"].values()),
        "mean_mode_average_success": mean(v["mode_average"]["success"] for v in per_task.values()),
        "max_mode_average_success": max(v["mode_average"]["success"] for v in per_task.values()),
        "per_task": per_task,
        "wall_s": {"demos": round(t_demos, 1), "total": round(time.time() - t0, 1)},
    }


# ----------------------------------------------------------------------------------------- policy benchmark
def _route_summary(report: dict, demo_entropy: dict[str, float]) -> dict:
    modes = report["modes"]
    demo_mean = float(np.mean([demo_entropy[t] for t in report["tasks"]])) if demo_entropy else math.nan
    return {
        "mean_success": report["mean_success"],
        "ci95": report["ci95"],
        "per_task": report["per_task"],
        "heldout_mean_success": (report.get("heldout") or {}).get("mean_success"),
        "rollout_entropy": {t: round(v["entropy"], 4) for t, v in modes["per_task"].items()},
        "mean_rollout_entropy": round(modes["mean_entropy"], 4),
        "entropy_vs_demos": round(modes["mean_entropy"] / demo_mean, 3) if demo_mean > 0 else None,
        "routes_successful": {k: round(v, 3) for k, v in modes["frequencies"].items()},
        "routes_failed": {k: round(v, 3) for k, v in modes["failed_frequencies"].items()},
        "per_task_routes": modes["per_task"],
    }


def evaluate_checkpoint(ckpt: Path, args: argparse.Namespace) -> dict:
    from dit_policy.eval.suites import evaluate
    from dit_policy.models.policy import Policy

    policy = Policy.from_pretrained(ckpt)
    policy.eval()
    t0 = time.time()
    out_dir = ckpt.parent.parent / "eval_multimodal" if ckpt.parent.name == "checkpoints" else None
    report = evaluate(policy, suite=SUITE, episodes_per_task=args.episodes_per_task, seed=args.seed,
                      workers=args.workers, heldout=not args.no_heldout, swap=False, progress=False,
                      checkpoint=str(ckpt), out_dir=out_dir)
    report["wall_s"]["eval_total"] = round(time.time() - t0, 1)
    return report


def resolve_checkpoint(path: str) -> Path:
    from dit_policy.training.checkpoint import latest_checkpoint

    p = Path(path)
    if (p / "model.safetensors").is_file():
        return p
    if (p / "checkpoints").is_dir():
        return Path(latest_checkpoint(p))
    raise SystemExit(f"error: {path} is neither a checkpoint dir (model.safetensors) nor a run dir")


def parse_checkpoints(text: str) -> dict[str, Path]:
    """`--checkpoints name=DIR[,name=DIR...]` -> {name: checkpoint dir} (each DIR resolved by resolve_checkpoint)."""
    targets = {}
    for item in text.split(","):
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"error: --checkpoints expects name=DIR[,name=DIR...], got '{item}'")
        targets[name] = resolve_checkpoint(path)
    return targets


def run_benchmark(args: argparse.Namespace) -> dict:
    from dit_policy.config import ConfigError, load_config
    from dit_policy.training.loop import train

    runs: dict[str, dict] = {}
    if args.checkpoints:
        for name, ckpt in parse_checkpoints(args.checkpoints).items():
            runs[name] = {"checkpoint": str(ckpt), "trained_here": False}
    else:
        names = args.variants.split(",")
        unknown = [n for n in names if n not in VARIANTS]
        if unknown:
            raise SystemExit(f"error: unknown variant(s) {unknown}, expected some of {list(VARIANTS)}")
        for name in names:
            overrides = ["logger=none", "eval.after_train=false", f"run_root={args.run_root}",
                         f"name={args.prefix}_{name}", *VARIANTS[name], *args.overrides]
            try:
                cfg = load_config(CONFIG, overrides)
            except ConfigError as e:  # e.g. policy.objective before the objective switch exists
                runs[name] = {"error": f"config: {e}", "overrides": overrides}
                continue
            shutil.rmtree(cfg.run_dir, ignore_errors=True)
            t0 = time.time()
            summary = train(cfg)
            runs[name] = {
                "checkpoint": str(resolve_checkpoint(str(cfg.run_dir))),
                "trained_here": True,
                "overrides": [*VARIANTS[name], *args.overrides],
                "steps": cfg.train.steps,
                "batch_size": cfg.train.batch_size,
                "final_loss": summary["final_loss"],
                "train_wall_s": round(time.time() - t0, 1),
                "data": cfg.data.root,
            }
    demo_entropy: dict[str, float] = {}
    demo_data = None
    for run in runs.values():
        if "error" in run:
            continue
        ckpt = Path(run["checkpoint"])
        if demo_data is None:  # the demos the first checkpoint was trained on
            demo_entropy, demo_data = _demo_entropy(ckpt, args.data)
        report = evaluate_checkpoint(ckpt, args)
        run.update(_route_summary(report, demo_entropy))
        run["eval_wall_s"] = report["wall_s"]["eval_total"]
    ok = {n: r for n, r in runs.items() if "error" not in r}
    dits = {n: r["mean_success"] for n, r in ok.items() if n != "mlp_bc"}
    best = max(dits, key=dits.get) if dits else None
    return {
        "benchmark": "multimodal",
        "suite": SUITE,
        "eval_seed": args.seed,
        "episodes_per_task": args.episodes_per_task,
        "demo_data": demo_data,
        "demo_entropy": demo_entropy,
        "demo_mean_entropy": float(np.mean(list(demo_entropy.values()))) if demo_entropy else None,
        "runs": runs,
        "best_dit": best,
        "best_dit_minus_mlp_bc": (round(dits[best] - ok["mlp_bc"]["mean_success"], 3)
                                  if best is not None and "mlp_bc" in ok else None),
    }


def _demo_entropy(ckpt: Path, data: str | None) -> tuple[dict[str, float], str | None]:
    """Normalized route entropy per task of the demos (from their manifest) and the dataset it came from:
    --data, else the data of the checkpoint's run (its run dir's config.yaml), else multimodal.yaml's."""
    import yaml

    roots = [data] if data else []
    run_cfg = ckpt.parent.parent / "config.yaml"
    for cfg_path in (run_cfg, CONFIG):
        if cfg_path.is_file():
            d = yaml.safe_load(cfg_path.read_text()).get("data", {})
            roots += [s["path"] for s in d.get("sources") or []] or ([d["root"]] if d.get("root") else [])
    for root in roots:
        path = Path(root) / "manifest.json"
        if path.is_file():
            entropy = json.loads(path.read_text())["provenance"].get("mode_entropy")
            if entropy:
                return entropy, str(root)
    return {}, None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check-demos", action="store_true", help="measure the demos' multimodality only")
    parser.add_argument("--episodes-per-task", type=int, default=20, help="eval episodes per task")
    parser.add_argument("--seed", type=int, default=0, help="eval seed (scenes disjoint from the demos)")
    parser.add_argument("--workers", type=int, default=2, help="env worker processes")
    parser.add_argument("--demos-per-task", type=int, default=20, help="--check-demos: demos per task")
    parser.add_argument("--demo-seed", type=int, default=0, help="--check-demos: seed of the generated demos")
    parser.add_argument("--data", default=None, help="the demos: --check-demos reads (or generates into) it; "
                        "training reads their route entropy from it (default: the runs' data)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"some of {list(VARIANTS)}")
    parser.add_argument("--checkpoints", default=None, help="name=DIR,... evaluate these instead of training")
    parser.add_argument("--run-root", default="runs", help="parent of the benchmark's run dirs")
    parser.add_argument("--prefix", default="bench_wall3", help="run dirs are <run-root>/<prefix>_<variant>")
    parser.add_argument("--no-heldout", action="store_true", help="skip the held-out paraphrase evaluation")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("overrides", nargs="*", help="config overrides (key=value) for every variant")
    args = parser.parse_args()
    if args.episodes_per_task < 1 or args.demos_per_task < 1 or args.workers < 1:
        raise SystemExit("error: --episodes-per-task, --demos-per-task and --workers must be >= 1")
    result = check_demos(args) if args.check_demos else run_benchmark(args)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if any("error" in r for r in result.get("runs", {}).values()):
        raise SystemExit(1)  # every other variant's figures are printed above


if __name__ == "__main__":
    main()
