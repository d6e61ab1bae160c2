"""Report helpers every suite shares, with no knowledge of any suite: the Wilson interval, success rates per
task, the common report fields (`base_report`), the robustness table of perturbed variants
(`perturbation_report`) and the checks of the episode counts and eval seed."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dit_policy.eval.runner import EpisodeResult

__all__ = ["base_report", "mean", "perturbation_report", "rates", "wilson_interval"]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z=1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, center - half), min(1.0, center + half)


def mean(xs: Sequence[bool | float]) -> float:
    """The mean of `xs`, 0.0 for none."""
    return float(sum(xs)) / len(xs) if xs else 0.0


def rates(results: Sequence[EpisodeResult], tasks: Sequence[str]) -> dict[str, float]:
    """Success rate per scene task (`EpisodeResult.env_task`), in `tasks` order."""
    return {t: mean([r.success for r in results if r.env_task == t]) for t in tasks}


def base_report(
    suite: str,
    tasks: Sequence[str],
    runs: Mapping[str, Sequence[EpisodeResult]],
    episodes_per_task: int,
    checkpoint: str | None,
    seed: int,
    max_steps: int,
) -> dict[str, Any]:
    """The report fields every suite shares: main success with its Wilson CI, per task, and held-out
    (`runs["heldout"]` when present); "instruction_swap" starts as None."""
    main = runs["main"]
    n_success = sum(r.success for r in main)
    report: dict[str, Any] = {
        "suite": suite,
        "tasks": list(tasks),
        "mean_success": n_success / len(main),
        "ci95": list(wilson_interval(n_success, len(main))),
        "per_task": rates(main, tasks),
        "episodes_per_task": episodes_per_task,
        "num_episodes": len(main),
        "checkpoint": checkpoint,
        "seed": seed,
        "max_steps": max_steps,
        "heldout": None,
        "instruction_swap": None,
    }
    if "heldout" in runs:
        report["heldout"] = {
            "mean_success": mean([r.success for r in runs["heldout"]]),
            "per_task": rates(runs["heldout"], tasks),
        }
    return report


def perturbation_report(report: Mapping[str, Any], runs: Mapping[str, Sequence[EpisodeResult]],
                        tasks: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Perturbation name -> {"mean_success", "ci95", "per_task" (by `EpisodeResult.task`, the base task),
    "ratio" (to the unperturbed main success; None when that is 0), "num_episodes", "instructions" (per task,
    what the policy was told)}."""
    out = {}
    for name, results in runs.items():
        wins = sum(r.success for r in results)
        rate = wins / len(results)
        out[name] = {
            "mean_success": rate,
            "ci95": list(wilson_interval(wins, len(results))),
            "per_task": {t: mean([r.success for r in results if r.task == t]) for t in tasks},
            "ratio": rate / report["mean_success"] if report["mean_success"] > 0 else None,
            "num_episodes": len(results),
            "instructions": {r.task: r.instruction for r in results},
        }
    return out
