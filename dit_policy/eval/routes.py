"""Report extras of the multimodal MetaWorld suite (wall3): which route each rollout took around the wall.

Every main-evaluation rollout is labelled from its states by `metaworld_wall.classify_route` (left / right of
the wall, over it, or none: the hand never got past the wall's plane). Per task the report gives the route
frequencies and normalized entropy of the SUCCESSFUL rollouts (does the policy keep both of the demos'
routes, or collapse onto one?) and the routes of the failed ones (how it fails: "none" is a hand stuck in
front of the wall, where the mean of the two routes leads).

    report["modes"] = {
        "labels": ["left", "right", "over", "none"], "modes": ["left", "right"],
        "per_task": {task: {"successes", "frequencies", "entropy", "failed", "failed_frequencies"}},
        "mean_entropy": mean over tasks of "entropy" (a task without successes counts 0),
        "frequencies": pooled over every task's successful rollouts,
        "failed_frequencies": pooled over the failed ones,
    }

Frequencies are fractions over `labels` (all zero when there are no rollouts of that kind); entropy is
H / log(len(modes)), so 1 is an even split between the demos' two routes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from dit_policy.envs.metaworld_wall import LABELS, MODES, classify_route, mode_frequencies, normalized_entropy
from dit_policy.eval.runner import EpisodeResult


def route_labels(results: Sequence[EpisodeResult]) -> list[str]:
    """The route of each rollout, from its kept states (run with `keep_states=True`)."""
    labels = []
    for r in results:
        if r.states is None:
            raise ValueError(f"episode {r.env_task} seed {r.seed} kept no states (run with keep_states=True)")
        labels.append(classify_route(r.states[:, :3]))  # (T, 3) hand xyz
    return labels


def route_report(
    tasks: Sequence[str], results: Sequence[EpisodeResult], labels: Sequence[str]
) -> dict[str, Any]:
    """The `report["modes"]` block (see the module doc) of `results` with their route `labels`."""
    if len(labels) != len(results):
        raise ValueError(f"{len(labels)} route labels for {len(results)} episodes")
    per_task: dict[str, Any] = {}
    ok_all: list[str] = []
    failed_all: list[str] = []
    for task in tasks:
        ok = [lab for r, lab in zip(results, labels) if r.env_task == task and r.success]
        failed = [lab for r, lab in zip(results, labels) if r.env_task == task and not r.success]
        ok_all += ok
        failed_all += failed
        per_task[task] = {
            "successes": len(ok),
            "frequencies": mode_frequencies(ok),
            "entropy": normalized_entropy(ok),
            "failed": len(failed),
            "failed_frequencies": mode_frequencies(failed),
        }
    return {
        "labels": list(LABELS),
        "modes": list(MODES),
        "per_task": per_task,
        "mean_entropy": sum(v["entropy"] for v in per_task.values()) / len(per_task) if per_task else 0.0,
        "frequencies": mode_frequencies(ok_all),
        "failed_frequencies": mode_frequencies(failed_all),
    }
