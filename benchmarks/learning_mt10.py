"""Learning benchmark: reproduce the default job (generate → train → evaluate) and print JSON.

    python benchmarks/learning_mt10.py                         # the DiT default job
    python benchmarks/learning_mt10.py policy.type=mlp_bc      # MLP-BC baseline, same data and budget
    python benchmarks/learning_mt10.py --out results.json train.steps=1500

Extra arguments are config overrides on top of configs/default.yaml. The run dir is
runs/bench_<policy>[_<tag>] unless `name=` is given; it is replaced if it exists.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dit_policy.config import load_config  # noqa: E402
from dit_policy.training.loop import train  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("--tag", default="", help="suffix of the run name")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg = load_config(args.config, ["logger=none", *args.overrides])
    if not any(o.startswith("name=") for o in args.overrides):
        cfg.name = f"bench_{cfg.policy.type}" + (f"_{args.tag}" if args.tag else "")
    shutil.rmtree(cfg.run_dir, ignore_errors=True)
    data_existed = (Path(cfg.data.root) / "manifest.json").is_file()
    t0 = time.time()
    summary = train(cfg)
    total = time.time() - t0
    report = summary.get("report", {})
    result = {
        "benchmark": "learning_mt10",
        "policy": cfg.policy.type,
        "overrides": args.overrides,
        "steps": cfg.train.steps,
        "batch_size": cfg.train.batch_size,
        "data_generated": not data_existed,
        "wall_s": {**summary["wall_s"], "total": round(total, 1)},
        "steps_per_s": round(cfg.train.steps / max(summary["wall_s"]["train"], 1e-9), 2),
        "final_loss": summary["final_loss"],
        "mean_success": report.get("mean_success"),
        "ci95": report.get("ci95"),
        "per_task": report.get("per_task"),
        "heldout_mean_success": (report.get("heldout") or {}).get("mean_success"),
        "swap_still_does_scene_task": (report.get("instruction_swap") or {}).get("still_does_scene_task"),
        "run_dir": summary["run_dir"],
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
