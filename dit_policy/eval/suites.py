"""Language-conditioned evaluation suites on MetaWorld (MT10, wall3): per-task success, held-out paraphrases
and an instruction-swap check. The multimodal suite "metaworld-wall3" also reports which route around the
wall each main rollout took (`dit_policy.eval.routes`: frequencies and entropy of the successful ones, routes
of the failed ones) in `report["modes"]` and each main episode's "route". The suite "ogbench-scene"
(OGBench scene-v0 subtasks and chains) lives in `dit_policy.eval.ogbench_suite`; `evaluate` and
`resolve_tasks` hand it over.

Three evaluations share one pool of env workers and the same scenes (reset seeds
`episode_seed("eval", seed, task, i)`, a range disjoint from every training demo):
  main     task A's scene, A's train paraphrases (round-robin)     -> per-task success, Wilson 95% CI
  heldout  task A's scene, A's held-out paraphrases (round-robin)  -> generalization to new wording
  swap     task A's scene, B's train paraphrases, B = next task    -> how often A is done anyway
A policy that reads the instruction scores high on main/heldout and low on swap; a policy that ignores
language and infers the task from the scene scores high on all three.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from typing import Any

from dit_policy.envs.metaworld_env import (
    EMBODIMENT,
    INSTRUCTIONS,
    MULTIMODAL_SUITES,
    SUITES,
    episode_seed,
    max_episode_steps,
    suite_tasks,
)
from dit_policy.eval.report import format_table, write_report
from dit_policy.eval.runner import (
    ChunkPolicy,
    EnvPool,
    Episode,
    EpisodeResult,
    policy_views,
    run_episodes,
    use_embodiment,
)
from dit_policy.eval.video import video_name, write_video

__all__ = [
    "available_suites",
    "build_episodes",
    "evaluate",
    "format_table",
    "resolve_tasks",
    "wilson_interval",
]

SUITE_PREFIX = "metaworld-"
OGBENCH_SUITE = "ogbench-scene"
DEFAULT_VIDEO_CAMERA = "corner2"  # videos of state-only policies
DEFAULT_VIDEO_SIZE = 224


def is_multimodal(suite: str) -> bool:
    """Whether `suite` is a MetaWorld suite whose experts take one of several routes (its report: "modes")."""
    return suite.startswith(SUITE_PREFIX) and suite.removeprefix(SUITE_PREFIX) in MULTIMODAL_SUITES


def available_suites() -> list[str]:
    """Suite names accepted by `evaluate`, e.g. "metaworld-mt10"."""
    return [SUITE_PREFIX + name for name in sorted(SUITES)] + [OGBENCH_SUITE]


def resolve_tasks(suite: str, tasks: Sequence[str] | None = None) -> tuple[str, ...]:
    """The suite's tasks, or the given subset of them (in the given order). ValueError names a bad value."""
    if suite == OGBENCH_SUITE:
        from dit_policy.eval.ogbench_suite import resolve_subtasks

        return resolve_subtasks(tasks)
    if not suite.startswith(SUITE_PREFIX) or suite.removeprefix(SUITE_PREFIX) not in SUITES:
        raise ValueError(f"unknown suite '{suite}', expected one of {available_suites()}")
    all_tasks = suite_tasks(suite.removeprefix(SUITE_PREFIX))
    if tasks is None:
        return all_tasks
    tasks = tuple(tasks)
    unknown = [t for t in tasks if t not in all_tasks]
    if unknown:
        raise ValueError(f"unknown task(s) {unknown} for suite '{suite}', expected some of {list(all_tasks)}")
    if not tasks or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be a non-empty list without repeats, got {list(tasks)}")
    return tasks


def _check_counts(episodes_per_task: int, seed: int) -> None:
    if not 1 <= episodes_per_task <= 10_000:
        raise ValueError(f"episodes_per_task must be in [1, 10000], got {episodes_per_task}")
    if not 0 <= seed < 99:
        raise ValueError(f"seed must be in [0, 99), got {seed}")


def build_episodes(
    tasks: Sequence[str], episodes_per_task: int, seed: int, kind: str = "main"
) -> list[Episode]:
    """Episodes of one evaluation: kind "main" (train paraphrases), "heldout" or "swap" (see module doc)."""
    if kind not in ("main", "heldout", "swap"):
        raise ValueError(f"kind must be 'main', 'heldout' or 'swap', got '{kind}'")
    episodes = []
    for k, scene in enumerate(tasks):
        asked = tasks[(k + 1) % len(tasks)] if kind == "swap" else scene
        train, heldout = INSTRUCTIONS[asked]
        texts = heldout if kind == "heldout" else train
        for i in range(episodes_per_task):
            episodes.append(
                Episode(asked, episode_seed("eval", seed, scene, i), texts[i % len(texts)], scene)
            )
    return episodes


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z=1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, center - half), min(1.0, center + half)


def _rates(results: Sequence[EpisodeResult], tasks: Sequence[str]) -> dict[str, float]:
    """Success rate per scene task, in `tasks` order."""
    return {t: _mean([r.success for r in results if r.env_task == t]) for t in tasks}


def _mean(xs: Sequence[bool | float]) -> float:
    return float(sum(xs)) / len(xs) if xs else 0.0


def base_report(suite: str, tasks: Sequence[str], runs: dict[str, list[EpisodeResult]], episodes_per_task: int,
                checkpoint: str | None, seed: int, max_steps: int) -> dict[str, Any]:
    """The report fields every suite shares: main success with its Wilson CI, per task, and held-out."""
    main = runs["main"]
    n_success = sum(r.success for r in main)
    report: dict[str, Any] = {
        "suite": suite,
        "tasks": list(tasks),
        "mean_success": n_success / len(main),
        "ci95": list(wilson_interval(n_success, len(main))),
        "per_task": _rates(main, tasks),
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
            "mean_success": _mean([r.success for r in runs["heldout"]]),
            "per_task": _rates(runs["heldout"], tasks),
        }
    return report


def evaluate(
    policy: ChunkPolicy,
    suite: str = "metaworld-mt10",
    episodes_per_task: int = 10,
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    workers: int = 2,
    heldout: bool = True,
    swap: bool = True,
    tasks: Sequence[str] | None = None,
    progress: bool = True,
    checkpoint: str | None = None,
    max_concurrent: int | None = None,
    max_steps: int | None = None,
    videos: int = 0,
    video_camera: str | None = None,
    video_size: int | None = None,
    video_fps: int = 30,
    chains: bool = True,
    calvin_chains: int = 0,
) -> dict[str, Any]:
    """Run the suite's main, held-out and instruction-swap evaluations; return (and optionally write) a report.

    Args:
        policy: the policy (runner.ChunkPolicy duck type); ExpertPolicy gives the suite's upper bound.
        suite: "metaworld-mt10", "metaworld-wall3" (multimodal: + routes), or "ogbench-scene" (see
            `ogbench_suite.evaluate_ogbench`; `swap` and the video options do not apply there).
        episodes_per_task: episodes per task in each evaluation.
        seed: evaluation seed in [0, 99); picks the reset seeds.
        out_dir: if given, write report.json, report.md and success.png there.
        workers: env worker processes.
        heldout: also evaluate with held-out paraphrases.
        swap: also run the instruction-swap check (needs at least two tasks; skipped otherwise).
        tasks: a subset of the suite's tasks (default: all).
        progress: show tqdm progress bars.
        checkpoint: checkpoint path or name recorded in the report.
        max_concurrent: the most episodes in flight at once (None: all of one evaluation).
        max_steps: env step limit per episode (default: the suite's, its tasks' longest `max_episode_steps`;
            per subtask for ogbench-scene).
        videos: record the first `videos` episodes of each task of the main evaluation as mp4 files in
            out_dir/videos/ (needs out_dir); 0 renders nothing extra.
        video_camera: camera of the videos (default: the policy's first camera, else "corner2").
        video_size: video frame size in pixels (default: the policy's image size, else 224).
        video_fps: frame rate of the videos (the env runs at 80 steps/s).
        chains: ogbench-scene only: also run the chains of OGBench's five eval tasks.
        calvin_chains: ogbench-scene only: also run this many CALVIN-protocol chains (`dit_policy.eval.chains`;
            report["calvin"]); 0 runs none.

    Returns:
        {"suite", "tasks", "mean_success", "ci95", "per_task", "episodes_per_task", "num_episodes",
         "checkpoint", "seed", "max_steps", "heldout": {"mean_success", "per_task"} | None,
         "instruction_swap": {"still_does_scene_task", "pairs": {"A<-B": rate}, "per_task"} | None,
         "wall_s": {"main", "heldout", "swap", "total"}, "episodes": [per-episode dicts],
         "videos": {task: [paths relative to out_dir]}}, and on a multimodal suite "modes" (see
        `dit_policy.eval.routes`) and a "route" in each main episode's dict.
    """
    if suite == OGBENCH_SUITE:
        from dit_policy.eval.ogbench_suite import evaluate_ogbench

        if videos:
            raise ValueError(f"videos are not supported on '{suite}' yet")
        return evaluate_ogbench(
            policy,
            episodes_per_task=episodes_per_task,
            seed=seed,
            out_dir=out_dir,
            workers=workers,
            heldout=heldout,
            chains=chains,
            tasks=tasks,
            progress=progress,
            checkpoint=checkpoint,
            max_concurrent=max_concurrent,
            max_steps=max_steps,
            calvin_chains=calvin_chains,
        )
    if calvin_chains:
        raise ValueError(f"CALVIN-protocol chains run on '{OGBENCH_SUITE}' only, not on '{suite}'")
    task_list = resolve_tasks(suite, tasks)
    _check_counts(episodes_per_task, seed)
    max_steps = max(max_episode_steps(t) for t in task_list) if max_steps is None else max_steps
    multimodal = is_multimodal(suite)
    if videos < 0:
        raise ValueError(f"videos must be >= 0, got {videos}")
    if videos and out_dir is None:
        raise ValueError("videos > 0 needs out_dir (the videos are written to out_dir/videos/)")
    with use_embodiment(policy, EMBODIMENT["name"]):  # a multi-robot policy: the Sawyer's cameras
        views = policy_views(policy)
    video_view = (
        video_camera or (views[0][0] if views else DEFAULT_VIDEO_CAMERA),
        int(video_size or (views[0][1] if views else DEFAULT_VIDEO_SIZE)),
    )
    do_swap = swap and len(task_list) >= 2
    t_start = time.perf_counter()
    wall: dict[str, float] = {}
    runs: dict[str, list[EpisodeResult]] = {}
    kinds = ["main"] + (["heldout"] if heldout else []) + (["swap"] if do_swap else [])
    with use_embodiment(policy, EMBODIMENT["name"]), EnvPool(workers) as pool:
        for kind in kinds:
            t0 = time.perf_counter()
            episodes = build_episodes(task_list, episodes_per_task, seed, kind)
            # build_episodes is task-major: episode i of a task sits at k * episodes_per_task + i
            record = (
                [j % episodes_per_task < videos for j in range(len(episodes))] if kind == "main" else None
            )
            runs[kind] = run_episodes(
                policy,
                episodes,
                pool=pool,
                max_concurrent=max_concurrent,
                max_steps=max_steps,
                progress=progress,
                desc=f"{suite} {kind}",
                record=record if videos else None,
                video_view=video_view if videos else None,
                keep_states=multimodal and kind == "main",
            )
            wall[kind] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_start

    main = runs["main"]
    report = base_report(suite, task_list, runs, episodes_per_task, checkpoint, seed, max_steps)
    if "swap" in runs:
        per_scene = _rates(runs["swap"], task_list)
        report["instruction_swap"] = {
            "still_does_scene_task": _mean([r.success for r in runs["swap"]]),
            "pairs": {
                f"{a}<-{task_list[(k + 1) % len(task_list)]}": per_scene[a] for k, a in enumerate(task_list)
            },
            "per_task": per_scene,
        }
    report["wall_s"] = wall
    report["videos"] = {}
    if videos and out_dir is not None:
        for j, r in enumerate(main):
            if r.frames is None:
                continue
            rel = f"videos/{video_name(r.env_task, j % episodes_per_task, r.instruction, r.success)}"
            write_video(os.path.join(out_dir, rel), r.frames, video_fps)
            report["videos"].setdefault(r.env_task, []).append(rel)
    labels: list[str] = []
    if multimodal:
        from dit_policy.eval.routes import route_labels, route_report

        labels = route_labels(main)
        report["modes"] = route_report(task_list, main, labels)
    report["episodes"] = [
        {
            "eval": kind,
            **{f: getattr(r, f) for f in ("task", "env_task", "instruction", "seed", "success", "steps")},
        }
        for kind, results in runs.items()
        for r in results
    ]
    for episode, label in zip(report["episodes"], labels):  # the main episodes come first, in order
        episode["route"] = label
    if out_dir is not None:
        write_report(report, out_dir)
    return report
