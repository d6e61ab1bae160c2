"""Objective benchmark: DDPM (DDIM sampling) against rectified flow (Euler) on MT10, at several sampling steps.

    python benchmarks/objectives.py --objectives ddpm,flow --steps-list 1,2,4,10
    python benchmarks/objectives.py --checkpoint-ddpm runs/mt10_default/checkpoints/last \\
        --checkpoint-flow runs/bench_obj_flow/checkpoints/last          # evaluate existing checkpoints only
    python benchmarks/objectives.py --objectives flow policy.flow.t_density=logit_normal --tag logitn

For each objective it trains the default job with `policy.objective=<objective>` (run dir
runs/bench_obj_<objective>[_<tag>], replaced if it exists; the job's own after-train evaluation is off), or
loads `--checkpoint-<objective>` and trains nothing. Then, for each number of sampling steps, it evaluates the
EMA checkpoint on the suite (main evaluation only; the eval seeds are the config's, disjoint from the demos)
and times batch-1 `predict_action_chunk` (median over --latency-calls after 5 warm-up calls, in this
process). Extra arguments are config overrides on top of --config (used for training and for the eval
settings: eval.suite, eval.episodes_per_task, eval.seed, eval.workers). Prints one JSON object; its `table`
has a row per (objective, steps): success, ci95 and latency in ms.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dit_policy.config import load_config  # noqa: E402
from dit_policy.diffusion import OBJECTIVES  # noqa: E402
from dit_policy.envs.metaworld_env import INSTRUCTIONS  # noqa: E402
from dit_policy.models.policy import Policy  # noqa: E402
from dit_policy.training.checkpoint import latest_checkpoint  # noqa: E402
from dit_policy.training.loop import train  # noqa: E402


def _csv(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def chunk_latency_ms(policy: Policy, instruction: str, calls: int) -> dict:
    """Batch-1 predict_action_chunk wall time (ms): median and p90 over `calls` after 5 warm-up calls."""
    obs: dict = {"state": torch.zeros(1, policy.obs_horizon, policy.state_dim)}
    if policy.cameras:
        size = policy.image_size
        obs["images"] = {c: torch.zeros(1, policy.obs_horizon, 3, size, size, dtype=torch.uint8)
                         for c in policy.cameras}
    lat = []
    for i in range(calls + 5):
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, [instruction])
        if i >= 5:
            lat.append((time.perf_counter() - t0) * 1000)
    return {"median": round(statistics.median(lat), 2), "p90": round(sorted(lat)[int(0.9 * (len(lat) - 1))], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    parser.add_argument("--objectives", default="ddpm,flow", help=f"comma-separated, of {sorted(OBJECTIVES)}")
    parser.add_argument("--steps-list", default="1,2,4,10", help="sampling steps to evaluate, comma-separated")
    for name in sorted(OBJECTIVES):
        parser.add_argument(f"--checkpoint-{name}", default=None,
                            help=f"evaluate this {name} checkpoint (or run dir) instead of training one")
    parser.add_argument("--tasks", default=None, help="a comma-separated subset of the suite's tasks")
    parser.add_argument("--episodes-per-task", type=int, default=None, help="default: eval.episodes_per_task")
    parser.add_argument("--latency-calls", type=int, default=50)
    parser.add_argument("--tag", default="", help="suffix of the run names")
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    from dit_policy.eval.suites import evaluate  # after the arguments: it imports the simulators

    objectives, steps_list = _csv(args.objectives), [int(k) for k in _csv(args.steps_list)]
    unknown = [o for o in objectives if o not in OBJECTIVES]
    if unknown or not objectives:
        parser.error(f"--objectives: unknown {unknown}, expected some of {sorted(OBJECTIVES)}")
    if not steps_list or min(steps_list) < 1:
        parser.error("--steps-list: needs positive integers")
    tasks = _csv(args.tasks) if args.tasks else None
    result: dict = {"benchmark": "objectives", "config": args.config, "overrides": args.overrides,
                    "steps_list": steps_list, "tasks": tasks, "runs": {}, "table": []}
    for objective in objectives:
        cfg = load_config(args.config, ["logger=none", *args.overrides, f"policy.objective={objective}",
                                        "eval.after_train=false"])
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)
        ckpt_arg = getattr(args, f"checkpoint_{objective}")
        run: dict = {}
        if ckpt_arg:
            ckpt = Path(ckpt_arg)
            ckpt = latest_checkpoint(ckpt) if (ckpt / "checkpoints").is_dir() else ckpt
        else:
            if not any(o.startswith("name=") for o in args.overrides):
                cfg.name = f"bench_obj_{objective}" + (f"_{args.tag}" if args.tag else "")
            shutil.rmtree(cfg.run_dir, ignore_errors=True)
            summary = train(cfg)
            ckpt = latest_checkpoint(cfg.run_dir)
            run |= {"steps": cfg.train.steps, "batch_size": cfg.train.batch_size, "final_loss": summary["final_loss"],
                    "train_wall_s": summary["wall_s"]}
        policy = Policy.from_pretrained(ckpt)
        if policy.cfg.objective != objective:
            raise SystemExit(f"--checkpoint-{objective} {ckpt} was trained with objective "
                             f"'{policy.cfg.objective}'")
        run |= {"checkpoint": str(ckpt.resolve()), "flow": vars(policy.cfg.flow) if objective == "flow" else None}
        result["runs"][objective] = run
        out_root = cfg.run_dir / "eval_objectives" if not ckpt_arg else None  # a given checkpoint is read-only
        for k in steps_list:
            if objective == "ddpm" and k > policy.cfg.num_train_timesteps:
                raise SystemExit(f"--steps-list: DDIM needs steps <= num_train_timesteps "
                                 f"({policy.cfg.num_train_timesteps}), got {k}")
            policy.num_inference_steps = k
            t0 = time.time()
            report = evaluate(policy, suite=cfg.eval.suite,
                              episodes_per_task=args.episodes_per_task or cfg.eval.episodes_per_task,
                              seed=cfg.eval.seed, out_dir=out_root / f"steps_{k}" if out_root else None,
                              workers=cfg.eval.workers, heldout=False, swap=False, tasks=tasks, progress=False,
                              checkpoint=str(ckpt))
            eval_s = time.time() - t0
            task = report["tasks"][0]
            instruction = INSTRUCTIONS[task][0][0] if task in INSTRUCTIONS else task
            lat = chunk_latency_ms(policy, instruction, args.latency_calls)
            result["table"].append({
                "objective": objective, "steps": k, "success": report["mean_success"], "ci95": report.get("ci95"),
                "latency_ms_b1": lat["median"], "latency_ms_b1_p90": lat["p90"],
                "episodes": report.get("num_episodes"), "eval_wall_s": round(eval_s, 1),
                "per_task": report["per_task"],
            })
    result["threads"] = torch.get_num_threads()
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
