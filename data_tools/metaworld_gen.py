"""Scripted-expert MetaWorld v3 demonstrations, written as episode shards (`data_tools.shards`).

Per task, episode indices 0, 1, 2, ... are rolled out with the task's scripted expert from the reset
seed `metaworld_env.episode_seed("train", seed, task, index)`. An episode is recorded until `extra_steps`
steps after its first success (or the task's `max_episode_steps`); failed episodes are dropped and counted,
and the first `episodes_per_task` successful indices are kept. Because a rollout depends only on its reset
seed, the output is the same for any number of workers.

The tasks and their instructions come from a registered MetaWorld suite (`dit_policy.eval.suites`, a
`MetaWorldSuite`), named by its registry name or by its `generate_name` (`dit-data generate metaworld
--suite mt10`, or `dit-data generate metaworld-mt10`); the dataset is "metaworld_<generate_name>".

Multimodal tasks (the wall tasks, `dit_policy.envs.metaworld_wall`): the expert picks the
episode's route from its reset seed (`begin(reset_seed)`), the route is stored as `meta["mode"]`, and an
episode whose trajectory `classify_route` labels otherwise is dropped as failed (counted in the manifest's
`provenance.mode_mismatch`, which also gives the kept routes per task and their normalized entropy).

Work is cut into chunks of (task, index range) and spread over a process pool (forkserver, or spawn
where there is no forkserver); each worker builds one env per task and reuses it. Episodes are written
in round-robin task order (ordinal 0 of every task, then ordinal 1, ...), so every shard mixes all tasks
and a streaming shuffle buffer sees all tasks early. Each episode gets one train paraphrase of its task,
cycling through them; held-out paraphrases never appear in the data.

With `cameras`, every step's frame of each camera is rendered offscreen (`metaworld_env.make_renderer`)
right before the expert acts, so frame t shows state t. Each camera's frames are encoded by the worker into
one file per episode (`dit_policy.data.codecs`), stored in the episode sample under
`codecs.file_name(camera, codec)` (e.g. `corner2.h264s`), and the manifest's embodiment lists
`cameras: [{name, height, width, codec, file}]`. Without cameras nothing is rendered and the shards are the
same bytes as a state-only run.
"""

from __future__ import annotations

import importlib.metadata
import math
import multiprocessing as mp
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from data_tools import collect
from data_tools.collect import collect_until, first_kept
from data_tools.shards import (
    Episode,
    camera_entries,
    check_camera_options,
    check_output_dir,
    render_provenance,
    worker_pool,
    write_dataset,
)
from dit_policy.data import codecs
from dit_policy.data.generators import check_fields
from dit_policy.envs import metaworld_env as mw
from dit_policy.envs.metaworld_wall import MODES, classify_route, normalized_entropy
from dit_policy.errors import GenerationError  # noqa: F401 - also <module>.GenerationError

CHUNK_EPISODES = 10  # episodes per work item; fixed so scheduling never depends on the worker count
MAX_EPISODE_INDEX = 10_000  # episode_seed accepts indices below this




@dataclass
class Rollout:
    """One expert rollout: states [T,39] float32 (observed before each action), actions [T,4] float32, and
    per camera one encoded file of the T frames (frame t rendered with state t; empty without cameras, and
    for failed rollouts, which are never written). `mode`: the route a multimodal expert took (else None);
    `mode_mismatch`: it succeeded, but `classify_route` disagrees with `mode` (so it counts as failed)."""

    task: str
    episode: int
    seed: int
    state: np.ndarray
    action: np.ndarray
    success: bool
    success_step: int | None
    frames: dict[str, bytes] = field(default_factory=dict)
    mode: str | None = None
    mode_mismatch: bool = False


def rollout(
    env,
    expert,
    task: str,
    episode: int,
    seed: int,
    extra_steps: int = 5,
    renderer: mw.CameraRenderer | None = None,
    codec: str = codecs.DEFAULT_CODEC,
) -> Rollout:
    """Run `expert` in `env` from the reset seed of (train, seed, task, episode) and record it.

    Stops `extra_steps` steps after the first success, or after `max_episode_steps(task)` steps. The recorded
    actions are the clipped float32 actions actually sent to the env. With a `renderer`, its cameras are
    rendered before every action and, if the rollout succeeded, encoded with `codec`. An expert with
    `begin(reset_seed) -> mode` (multimodal) is told the episode's reset seed first.
    """
    reset_seed = mw.episode_seed("train", seed, task, episode)
    obs = mw.reset(env, reset_seed)
    begin = getattr(expert, "begin", None)
    mode = begin(reset_seed) if begin is not None else None
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    images: dict[str, list[np.ndarray]] = {c: [] for c in (renderer.cameras if renderer else ())}
    success_step: int | None = None
    for t in range(mw.max_episode_steps(task)):
        action = np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)
        states.append(obs)
        actions.append(action)
        if renderer is not None:
            for cam, image in renderer.render().items():
                images[cam].append(image)
        obs, success = mw.step(env, action)
        if success and success_step is None:
            success_step = t
        if success_step is not None and t >= success_step + extra_steps:
            break
    state = np.stack(states)  # (T, 39)
    success_ok = success_step is not None
    mismatch = success_ok and mode is not None and classify_route(state[:, :3]) != mode
    success_ok = success_ok and not mismatch
    frames = {c: codecs.encode_frames(np.stack(v), codec) for c, v in images.items()} if success_ok else {}
    return Rollout(
        task, episode, reset_seed, state, np.stack(actions), success_ok, success_step, frames, mode, mismatch
    )


_ENV_CACHE: dict[tuple, tuple] = {}  # per process: (task, routes) -> (env, expert), built on first use
_RENDERER_CACHE: dict[tuple, mw.CameraRenderer] = {}  # per process: (task, cameras, size) -> renderer
MAX_RENDERERS = 2  # per process; a GL context holds ~70 MB and takes ~0.4 s to make, chunks come task by task


def _env_and_expert(task: str, routes: bool = True) -> tuple:
    if (task, routes) not in _ENV_CACHE:
        _ENV_CACHE[task, routes] = (mw.make_env(task), mw.make_expert(task, routes))
    return _ENV_CACHE[task, routes]


def _renderer(task: str, cameras: tuple[str, ...], size: int, routes: bool = True) -> mw.CameraRenderer | None:
    if not cameras:
        return None
    key = (task, cameras, size, routes)
    if key not in _RENDERER_CACHE:
        while len(_RENDERER_CACHE) >= MAX_RENDERERS:  # close the oldest (dicts keep insertion order)
            _RENDERER_CACHE.pop(next(iter(_RENDERER_CACHE))).close()
        _RENDERER_CACHE[key] = mw.make_renderer(_env_and_expert(task, routes)[0], list(cameras), size)
    return _RENDERER_CACHE[key]


def _clear_caches() -> None:
    for renderer in _RENDERER_CACHE.values():
        renderer.close()
    _RENDERER_CACHE.clear()
    _ENV_CACHE.clear()


def _run_chunk(work: tuple) -> list[Rollout]:
    """Worker entry point: roll out episodes [start, stop) of `task` (rendering `cameras`, if any); `routes`:
    the wall tasks' two-route experts (else MetaWorld's own, see `metaworld_env.make_expert`)."""
    task, start, stop, seed, extra_steps, cameras, size, codec, routes = work
    env, expert = _env_and_expert(task, routes)
    renderer = _renderer(task, cameras, size, routes)
    return [rollout(env, expert, task, ep, seed, extra_steps, renderer, codec) for ep in range(start, stop)]


def collect_rollouts(
    tasks: Sequence[str],
    episodes_per_task: int,
    seed: int = 0,
    extra_steps: int = 5,
    workers: int = 1,
    progress: bool = True,
    cameras: Sequence[str] | None = None,
    image_size: int = 128,
    codec: str = codecs.DEFAULT_CODEC,
    failed_rollouts: dict[str, list[Rollout]] | None = None,
    routes: bool = True,
) -> tuple[dict[str, list[Rollout]], dict[str, int]]:
    """The first `episodes_per_task` successful rollouts of each task, and each task's failure count.
    `failed_rollouts`, if given, is filled with each task's counted failed rollouts. `routes=False` runs
    MetaWorld's own single-route experts on the wall tasks (suite mt50) instead of the two-route ones.

    Runs in rounds (`data_tools.collect.collect_until`); failures are counted only below the last kept index,
    so neither the counts nor the kept episodes depend on the margin or the worker count.
    """
    cap = min(MAX_EPISODE_INDEX, 2 * episodes_per_task + 20)
    cams = tuple(cameras or ())
    first_round_chunks = len(tasks) * math.ceil(math.ceil(1.05 * episodes_per_task) / CHUNK_EPISODES)
    workers = min(workers, first_round_chunks)
    bar = tqdm(total=0, unit="ep", desc="metaworld episodes", disable=not progress, dynamic_ncols=True)
    pool = worker_pool(workers, ["metaworld", "metaworld.policies", "data_tools.metaworld_gen"]) if workers > 1 else None
    try:
        done = collect_until(
            tasks, episodes_per_task, cap, CHUNK_EPISODES,
            lambda task, start, stop: (task, start, stop, seed, extra_steps, cams, image_size, codec, routes),
            _run_chunk, lambda r: (r.task, r.episode), lambda r: r.success,
            lambda task, have, tried: f"the {task} expert succeeded only {have} times in {tried} episodes; "
                                      f"need {episodes_per_task}",
            pool, bar, ("failed", lambda r: not r.success))
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        else:
            _clear_caches()  # don't keep MuJoCo envs or GL contexts alive in a caller's (trainer's) process
    kept: dict[str, list[Rollout]] = {}
    failures: dict[str, int] = {}
    for task in tasks:
        kept[task], tried = first_kept(done[task], episodes_per_task, lambda r: r.success)
        failed_rollouts_of = [r for r in tried if not r.success]
        failures[task] = len(failed_rollouts_of)
        if failed_rollouts is not None:
            failed_rollouts[task] = failed_rollouts_of
    return kept, failures


def mode_provenance(kept: dict[str, list[Rollout]], failed: dict[str, list[Rollout]]) -> dict:
    """The routes of the multimodal tasks' kept demos: per task the count of each route, the routes'
    normalized entropy, failed rollouts per route, and successes dropped because the classifier disagreed."""
    multi = [t for t, rs in kept.items() if rs and rs[0].mode is not None]
    return {
        "modes": {t: {m: sum(r.mode == m for r in kept[t]) for m in MODES} for t in multi},
        "mode_entropy": {t: round(normalized_entropy([r.mode for r in kept[t]]), 4) for t in multi},
        "failed_episodes_per_mode": {
            t: {m: sum(r.mode == m for r in failed[t]) for m in MODES} for t in multi
        },
        "mode_mismatch": {t: sum(r.mode_mismatch for r in failed[t]) for t in multi},
    }


def _episodes(
    kept: dict[str, list[Rollout]], tasks: Sequence[str], dataset: str, codec: str = codecs.DEFAULT_CODEC,
    state_layout: str = "full",
) -> Iterator[Episode]:
    """Shard order: ordinal-major, task-minor (every task's k-th episode, then the (k+1)-th); states in
    `state_layout` (`metaworld_env.layout_state`)."""
    robot = mw.embodiment(state_layout)["name"]
    n = max(len(v) for v in kept.values())
    for k in range(n):
        for task in tasks:
            if k >= len(kept[task]):
                continue
            r = kept[task][k]
            train = mw.INSTRUCTIONS[task][0]
            instruction = train[k % len(train)]
            length = len(r.state)
            meta = {
                "dataset": dataset,
                "embodiment": robot,
                "task": task,
                "instruction": instruction,
                "segments": [{"start": 0, "end": length, "instruction": instruction}],
                "fps": mw.EMBODIMENT["fps"],
                "length": length,
                "seed": r.seed,
                "episode": r.episode,
                "success_step": r.success_step,
            }
            if r.mode is not None:
                meta["mode"] = r.mode
            extras = {codecs.file_name(cam, codec): data for cam, data in r.frames.items()}
            yield Episode(
                key=f"{task}__{r.episode:05d}", meta=meta, state=mw.layout_state(state_layout, r.state),
                action=r.action, extras=extras,
            )


def metaworld_suite(name: str | None = None) -> Any:
    """The registered MetaWorld suite (a `MetaWorldSuite`) named `name`: its registry name or its
    `generate_name`; None: the registry's default suite. ValueError names the known ones."""
    from dit_policy.eval.suites import DEFAULT_SUITE, get_suite, list_suites

    suites = [get_suite(n) for n in list_suites()]
    ours = [s for s in suites if s.generator == NAME]
    name = DEFAULT_SUITE if name is None else name
    for s in ours:
        if name in (s.name, s.generate_name):
            return s
    raise ValueError(f"unknown MetaWorld suite '{name}', expected one of {[s.generate_name for s in ours]} "
                     f"(or {[s.name for s in ours]})")


def generate_metaworld(
    out_dir: str | Path,
    suite: str | None = None,
    episodes_per_task: int = 50,
    workers: int | None = None,
    seed: int = 0,
    episodes_per_shard: int = 100,
    extra_steps: int = 5,
    overwrite: bool = False,
    progress: bool = True,
    tasks: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    image_size: int = 128,
    codec: str = codecs.DEFAULT_CODEC,
    state_layout: str = "full",
) -> dict:
    """Generate scripted-expert demos for `suite` (`metaworld_suite(suite)`; default: the default suite) or
    the `tasks` subset of it into `out_dir`.

    `cameras` (names from `metaworld_env.CAMERAS`, e.g. ["corner2", "gripperPOV"]) adds each step's
    `image_size` x `image_size` RGB frames, one `codec` file per camera per episode (see the module doc).
    `state_layout` (`metaworld_env.STATE_LAYOUTS`): full (MetaWorld's 39-D observation, "sawyer_metaworld")
    or proprio (hand and gripper only, 8-D, "sawyer_metaworld_proprio": for policies that see the scene in
    camera frames). The experts always act on the full observation.
    Returns the manifest that was written to `out_dir/manifest.json`. `workers=None` uses up to 8 CPUs.
    Raises ValueError for bad arguments and FileExistsError if `out_dir` is non-empty and not `overwrite`.
    """
    spec = metaworld_suite(suite)
    suite = spec.generate_name
    suite_tasks = spec.tasks()
    tasks = list(suite_tasks if tasks is None else tasks)
    unknown = [t for t in tasks if t not in suite_tasks]
    if unknown or not tasks or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be distinct tasks of suite {suite!r}, got {tasks}")
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    if episodes_per_task > MAX_EPISODE_INDEX // 2 - 10:
        raise ValueError(
            f"episodes_per_task must be <= {MAX_EPISODE_INDEX // 2 - 10}, got {episodes_per_task}"
        )
    if extra_steps < 0:
        raise ValueError(f"extra_steps must be >= 0, got {extra_steps}")
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    mw.episode_seed("train", seed, tasks[0], 0)  # validates the seed range
    mw.check_layout(state_layout)
    cameras = list(cameras or [])
    if cameras:
        check_camera_options(cameras, mw.CAMERAS, image_size, codec, "MetaWorld")
    if workers is None:
        workers = min(mp.cpu_count(), 8)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    check_output_dir(out_dir, overwrite)  # fail before spending minutes on rollouts

    dataset = f"metaworld_{suite}"
    provenance = collect.provenance(
        "data_tools.metaworld_gen", metaworld_version=importlib.metadata.version("metaworld"), suite=suite,
        seed=seed, episodes_per_task=episodes_per_task, extra_steps=extra_steps,
        max_episode_steps=max(mw.max_episode_steps(t) for t in tasks), state_layout=state_layout)
    embodiment = mw.embodiment(state_layout)
    if cameras:
        provenance["render"] = render_provenance(
            "metaworld_env.CameraRenderer (no multisampling, shadows or reflections)",
            [c for c in cameras if c in mw.UPSIDE_DOWN_CAMERAS], codec)
        embodiment["cameras"] = camera_entries(cameras, image_size, codec)
    failed: dict[str, list[Rollout]] = {}
    kept, failures = collect_rollouts(
        tasks, episodes_per_task, seed, extra_steps, workers, progress, cameras, image_size, codec, failed,
        routes=spec.route_experts,
    )
    provenance["failed_episodes"] = failures
    if any(r.mode is not None for rs in kept.values() for r in rs):
        provenance.update(mode_provenance(kept, failed))
    instructions = {
        t: {"train": list(spec.instructions(t)[0]), "heldout": list(spec.instructions(t)[1])} for t in tasks
    }
    return write_dataset(
        out_dir,
        _episodes(kept, tasks, dataset, codec, state_layout),
        embodiment=embodiment,
        dataset_name=dataset,
        tasks=tasks,
        instructions=instructions,
        provenance=provenance,
        episodes_per_shard=episodes_per_shard,
        overwrite=overwrite,
    )


# --- dit-data generate (data_tools.generate) ------------------------------------------------------------

NAME = "metaworld"
HELP = "MetaWorld v3 scripted experts (Sawyer; state, optional cameras)"


@dataclass
class Options:
    """MetaWorld's own generation options: `data.generate.options` of a training config, and the flags of
    `dit-data generate metaworld` (each field's metadata gives its flag and help)."""

    state_layout: str = field(default="full", metadata={
        "flag": "--state", "choices": tuple(mw.STATE_LAYOUTS),
        "help": "state layout: full (MetaWorld's 39-D observation) or proprio (hand and gripper only, 8-D: with "
                "cameras, a policy that sees objects and goals in the images only)"})
    extra_steps: int = field(default=5, metadata={"min": 0, "help": "steps recorded after the first success"})

    def __post_init__(self) -> None:
        check_fields(self, NAME)


def add_arguments(p: Any, fixed: dict[str, Any]) -> None:
    """The options of `dit-data generate metaworld` (or of a MetaWorld suite: `fixed` gives its suite)."""
    from data_tools.generate import add_option, add_options, add_output_options, non_negative, positive

    add_option(p, fixed, "--suite", default=None,
               help="MetaWorld suite: a registered suite or its short name (default: the default suite)")
    add_option(p, fixed, "--tasks", nargs="+", default=None, help="only these tasks of the suite")
    add_option(p, fixed, "--episodes-per-task", type=positive, required=True, help="successful episodes per task")
    add_option(p, fixed, "--out", required=True, help="output dataset directory")
    add_option(p, fixed, "--workers", type=positive, default=None, help="worker processes (default: CPUs, <= 8)")
    add_option(p, fixed, "--seed", type=non_negative, default=0, help="dataset seed in [0, 99) (default: 0)")
    add_option(p, fixed, "--episodes-per-shard", type=positive, default=100, help="episodes per tar shard")
    add_options(p, fixed, Options)
    add_output_options(p, fixed, mw.CAMERAS, example="corner2,gripperPOV")


def run(args: Any) -> int:
    """`dit-data generate metaworld ...`: generate, then print one summary line."""
    from data_tools.generate import options_from_args

    return collect.run_cli(
        args, generate_metaworld,
        lambda prov: f"{sum(prov['failed_episodes'].values())} failed rollouts dropped",
        suite=args.suite, episodes_per_task=args.episodes_per_task, workers=args.workers, seed=args.seed,
        episodes_per_shard=args.episodes_per_shard, tasks=args.tasks, **asdict(options_from_args(Options, args)))


def from_config(root: str | Path, gen: Any) -> dict:
    """The training job's `data.generate` (a GenerateConfig): MetaWorld demos of `gen.suite` into `root`."""
    print(f"No dataset at {root}: generating MetaWorld {metaworld_suite(gen.suite).generate_name} demos "
          f"({gen.episodes_per_task} episodes per task, {gen.workers} workers) ...", flush=True)
    return generate_metaworld(root, suite=gen.suite, episodes_per_task=gen.episodes_per_task,
                              workers=gen.workers, seed=gen.seed, tasks=gen.tasks, cameras=gen.cameras or None,
                              image_size=gen.image_size, codec=gen.codec, **asdict(Options(**gen.options)))
