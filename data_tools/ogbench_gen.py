"""OGBench `scene-v0` play data: chains of oracle-driven subtasks, as language-segmented episode shards.

Episode index i (0, 1, 2, ...) is one persistent scene reset from `ogbench_env.episode_seed("train", seed, i)`
(random arm pose, cube pose, button locks, drawer and window positions). Then, K times, a subtask is drawn
from the subtasks feasible in the current scene (`ogbench_env.feasible_subtasks`, with the odds of
`SUBTASK_WEIGHTS`, which balance the subtasks) and driven by OGBench's scripted oracle for it until the
oracle is done (it ends by retracting the arm to a random pose), CALVIN-style. Every subtask becomes one
language segment [start, end) of the episode with a train paraphrase drawn at random; segments tile the
episode, so every frame carries an instruction.

A subtask that fails (its success check is false when the oracle is done, the cube leaves the
table/drawer, or the oracle runs out of steps) ends the episode there: its frames are discarded and the
successful prefix is kept (the scene after a failure is not a clean start for the next instruction). An
episode whose first subtask fails is dropped. Attempts and failures per subtask, truncated and dropped
episodes are recorded in the manifest's provenance. Held-out paraphrases never appear in the data.

Every random draw (scene, subtask choice, paraphrase, cube target, oracle noise) is seeded from the
episode's reset seed, so episode i is the same for any number of workers; the first `episodes` kept
indices are written in index order.

With `cameras` (`ogbench_env.CAMERAS`: front, front_pixels), every step's frame of each camera is rendered
offscreen (`ogbench_env.make_renderer`, the fast flags of `dit_policy.envs.render`) right before the oracle's
action is executed, so frame t shows state t; the frames of a discarded failed subtask are discarded with
its states. Like `metaworld_gen`, each camera's frames are encoded by the worker into one file per episode
(`dit_policy.data.codecs`) stored under `codecs.file_name(camera, codec)` (e.g. `front.h264s`), and the
manifest's embodiment lists `cameras: [{name, height, width, codec, file}]`. Rendering draws no random
numbers, so the states and actions are the same bytes with or without cameras.
"""

from __future__ import annotations

import importlib.metadata
import math
import multiprocessing as mp
import time
from collections import Counter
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
from dit_policy.envs import ogbench_env as og
from dit_policy.envs import ogbench_oracle as oracle_mod
from dit_policy.errors import GenerationError  # noqa: F401 - also <module>.GenerationError

CHUNK_EPISODES = 4  # episode indices per work item; fixed so scheduling never depends on the worker count
MAX_EPISODE_INDEX = 1_000_000

# Relative odds of drawing each feasible subtask. Uniform odds over-sample the cube moves (two of three
# spots are almost always feasible; 37% of subtasks) and the buttons, and starve put_cube_in_drawer (4%:
# it needs an open drawer). These weights give every subtask 7-10% of the draws (Monte Carlo of 20k draws
# over the scene's state machine with K=4).
SUBTASK_WEIGHTS: dict[str, float] = {
    **dict.fromkeys(("open_drawer", "close_drawer", "open_window", "close_window"), 2.0),
    **dict.fromkeys(("unlock_drawer", "lock_drawer", "unlock_window", "lock_window"), 1.0),
    "put_cube_in_drawer": 4.0,
    **dict.fromkeys(("move_cube_left", "move_cube_middle", "move_cube_right"), 0.8),
}




@dataclass
class ChainRollout:
    """One play episode: the successful prefix of a chain of subtasks.

    `state` [T,40] float32 is observed before each action; `action` [T,5] float32 is what was executed.
    `attempted` lists every subtask tried (the last one failed if `failed` is set).
    """

    episode: int
    seed: int
    state: np.ndarray
    action: np.ndarray
    segments: list[dict]
    attempted: list[str]
    failed: str | None = None
    failed_unhealthy: bool = False
    steps: int = 0  # env steps simulated, including those of a discarded failed subtask
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)
    frames: dict[str, bytes] = field(default_factory=dict)  # camera -> encoded [T, h, w, 3] (kept prefix)


def rollout_chain(env, oracles: dict, episode: int, seed: int, subtasks_per_episode: int, renderer=None,
                  codec: str = codecs.DEFAULT_CODEC, action_noise: float = 0.0) -> ChainRollout:
    """Roll out the chain of episode index `episode` (see the module docstring).

    With a `renderer`, its cameras are rendered before every action and the kept prefix is encoded with `codec`.
    """
    start_time = time.perf_counter()
    reset_seed = og.episode_seed("train", seed, episode)
    rng = np.random.default_rng(reset_seed)
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    segments: list[dict] = []
    attempted: list[str] = []
    images: dict[str, list[np.ndarray]] = {c: [] for c in (renderer.cameras if renderer else ())}
    failed, unhealthy, steps = None, False, 0
    with oracle_mod.seeded_global_rng(reset_seed):  # the OGBench oracles draw from NumPy's global RNG
        state, _ = og.reset(env, reset_seed)
        for _ in range(subtasks_per_episode):
            feasible = og.feasible_subtasks(env)
            odds = np.array([SUBTASK_WEIGHTS[t] for t in feasible])
            subtask = feasible[int(rng.choice(len(feasible), p=odds / odds.sum()))]
            train = og.instructions(subtask, "train")
            instruction = train[int(rng.integers(len(train)))]
            attempted.append(subtask)
            result, state = oracle_mod.run_subtask(env, oracles, subtask, state, rng, renderer=renderer,
                                                   action_noise=action_noise)
            steps += len(result.actions)
            if not result.success:
                failed, unhealthy = subtask, not result.healthy
                break
            begin = sum(len(a) for a in actions)
            segments.append(
                {
                    "start": begin,
                    "end": begin + len(result.actions),
                    "instruction": instruction,
                    "subtask": subtask,
                }
            )
            states.append(result.states)
            actions.append(result.actions)
            for cam, frames in (result.frames or {}).items():
                images[cam].append(frames)  # (T_k, h, w, 3)
    encoded = {c: codecs.encode_frames(np.concatenate(v), codec) for c, v in images.items()} if segments else {}
    empty_s = np.zeros((0, og.EMBODIMENT["state_dim"]), np.float32)
    empty_a = np.zeros((0, og.EMBODIMENT["action_dim"]), np.float32)
    return ChainRollout(
        episode=episode,
        seed=reset_seed,
        state=np.concatenate(states) if states else empty_s,
        action=np.concatenate(actions) if actions else empty_a,
        segments=segments,
        attempted=attempted,
        failed=failed,
        failed_unhealthy=unhealthy,
        steps=steps,
        seconds=time.perf_counter() - start_time,
        frames=encoded,
    )


_ENV_CACHE: dict[tuple, tuple] = {}  # per process: (env, oracle kind) -> (env, oracles), built on first use
_RENDERER_CACHE: dict[tuple, object] = {}  # per process: (env, oracle kind, cameras, size) -> renderer


def _env_and_oracles(env_name: str, oracle: str) -> tuple:
    if (env_name, oracle) not in _ENV_CACHE:
        env = og.make_env(env_name)
        _ENV_CACHE[(env_name, oracle)] = (env, oracle_mod.make_oracles(env, oracle))
    return _ENV_CACHE[(env_name, oracle)]


def _renderer(env_name: str, oracle: str, cameras: tuple[str, ...], size: int):
    """The renderer of the cached env (one GL context per process: every chunk uses the same env)."""
    if not cameras:
        return None
    key = (env_name, oracle, cameras, size)
    if key not in _RENDERER_CACHE:
        _RENDERER_CACHE[key] = og.make_renderer(_env_and_oracles(env_name, oracle)[0], list(cameras), size)
    return _RENDERER_CACHE[key]


def _clear_caches() -> None:
    for renderer in _RENDERER_CACHE.values():
        renderer.close()
    _RENDERER_CACHE.clear()
    _ENV_CACHE.clear()


def _run_chunk(work: tuple) -> list[ChainRollout]:
    """Worker entry point: roll out episode indices [start, stop) (rendering `cameras`, if any)."""
    env_name, oracle, start, stop, seed, k, cameras, size, codec, noise = work
    env, oracles = _env_and_oracles(env_name, oracle)
    renderer = _renderer(env_name, oracle, cameras, size)
    return [rollout_chain(env, oracles, ep, seed, k, renderer, codec, noise) for ep in range(start, stop)]


def collect_chains(
    episodes: int,
    env: str = "scene",
    seed: int = 0,
    subtasks_per_episode: int = 4,
    workers: int = 1,
    oracle: str = "plan",
    progress: bool = True,
    cameras: tuple[str, ...] = (),
    image_size: int = 128,
    codec: str = codecs.DEFAULT_CODEC,
    action_noise: float = 0.0,
) -> tuple[list[ChainRollout], list[ChainRollout]]:
    """The first `episodes` kept chains (index order), and every attempted chain below the last kept index.

    Runs in rounds (`data_tools.collect.collect_until`); only indices up to the last kept one are reported, so
    neither the kept chains nor the reported failures depend on the margin or the worker count.
    """
    cap = min(MAX_EPISODE_INDEX, 3 * episodes + 20)
    workers = min(workers, math.ceil(math.ceil(1.05 * episodes) / CHUNK_EPISODES))
    bar = tqdm(total=0, unit="ep", desc=f"ogbench {env} episodes", disable=not progress, dynamic_ncols=True)
    # triton before OGBench: dm_control opens EGL at import (MUJOCO_GL=egl), see ogbench_env.make_env
    preload = ["triton", "ogbench.manipspace.envs.scene_env", "data_tools.ogbench_gen"]
    pool = worker_pool(workers, preload) if workers > 1 else None
    try:
        done = collect_until(
            [None], episodes, cap, CHUNK_EPISODES,
            lambda _, start, stop: (env, oracle, start, stop, seed, subtasks_per_episode, tuple(cameras),
                                    image_size, codec, action_noise),
            _run_chunk, lambda r: (None, r.episode), lambda r: bool(r.segments),
            lambda _, have, tried: f"only {have} of {tried} OGBench {env} chains had a successful first subtask; "
                                   f"need {episodes}",
            pool, bar, ("failed_subtasks", lambda r: r.failed is not None))
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        else:
            _clear_caches()  # don't keep MuJoCo envs or GL contexts alive in a caller's process
    return first_kept(done[None], episodes, lambda r: bool(r.segments))


def _episodes(kept: list[ChainRollout], dataset: str, oracle: str, codec: str = codecs.DEFAULT_CODEC,
              layout: str = "scene") -> Iterator[Episode]:
    name = og.embodiment(layout)["name"]
    for r in kept:
        meta = {
            "dataset": dataset,
            "embodiment": name,
            "task": "scene",
            "instruction": r.segments[0]["instruction"],
            "segments": r.segments,
            "fps": og.EMBODIMENT["fps"],
            "length": len(r.state),
            "seed": r.seed,
            "episode": r.episode,
            "oracle": oracle,
            "subtasks_attempted": r.attempted,
            "truncated_at": r.failed,
        }
        extras = {codecs.file_name(cam, codec): data for cam, data in r.frames.items()}
        state = og.layout_state(layout, r.state)
        yield Episode(key=f"scene__{r.episode:06d}", meta=meta, state=state, action=r.action, extras=extras)


def _summary(attempted: list[ChainRollout], kept: list[ChainRollout], wall: float) -> dict:
    tries: Counter = Counter()
    fails: Counter = Counter()
    for r in attempted:
        tries.update(r.attempted)
        if r.failed is not None:
            fails[r.failed] += 1
    steps = sum(r.steps for r in attempted)
    busy = sum(r.seconds for r in attempted)  # rollout time summed over workers, without env builds
    return {
        "subtask_attempts": {t: tries[t] for t in og.SUBTASKS},
        "subtask_failures": {t: fails[t] for t in og.SUBTASKS},
        "unhealthy_failures": sum(r.failed_unhealthy for r in attempted),
        "episodes_attempted": len(attempted),
        "episodes_truncated": sum(r.failed is not None for r in kept),
        "episodes_dropped": sum(not r.segments for r in attempted),
        # the key `dit-data inspect` shows (metaworld: failures per task); here: episodes hit by a failure
        "failed_episodes": {
            "truncated": sum(r.failed is not None for r in kept),
            "dropped": sum(not r.segments for r in attempted),
        },
        "env_steps_simulated": steps,
        "wall_seconds": round(wall, 2),
        "episodes_per_second": round(len(attempted) / wall, 3) if wall > 0 else None,
        "env_steps_per_second": round(steps / wall, 1) if wall > 0 else None,
        "env_steps_per_second_per_worker": round(steps / busy, 1) if busy > 0 else None,
    }


def generate_ogbench(
    out_dir: str | Path,
    env: str = "scene",
    episodes: int = 100,
    workers: int | None = None,
    seed: int = 0,
    subtasks_per_episode: int = 4,
    episodes_per_shard: int = 100,
    overwrite: bool = False,
    progress: bool = True,
    oracle: str = "plan",
    cameras: Sequence[str] | None = None,
    image_size: int = 128,
    codec: str = codecs.DEFAULT_CODEC,
    state_layout: str = "scene",
    action_noise: float = 0.0,
) -> dict:
    """Generate `episodes` OGBench play episodes of `env` into `out_dir`; return the written manifest.

    `state_layout` ("scene": OGBench's 40-d observation; "relative": + the cube and handles relative to the
    gripper, `ogbench_env.relative_state`; "proprio": the arm and gripper only) sets the states written and the
    embodiment they are named by.
    `action_noise` > 0: the env executes each oracle action plus Gaussian noise of that std, and the demos
    record the oracle's own action (DART-style, `ogbench_oracle.run_subtask`).

    `cameras` (names from `ogbench_env.CAMERAS`, e.g. ["front"]) adds each step's `image_size` x `image_size`
    RGB frames, one `codec` file per camera per episode (see the module doc). `workers=None` uses up to 8 CPUs.
    Raises ValueError for bad arguments, FileExistsError if `out_dir` is non-empty and not `overwrite`, and
    GenerationError if the oracles fail far too often.
    """
    if env not in og.ENV_NAMES:
        raise ValueError(f"unknown OGBench env '{env}', expected one of {list(og.ENV_NAMES)}")
    og.embodiment(state_layout)  # validates the layout
    if not 0.0 <= action_noise <= 1.0:
        raise ValueError(f"action_noise must be in [0, 1], got {action_noise}")
    if oracle not in oracle_mod.ORACLE_KINDS:
        raise ValueError(f"oracle must be one of {list(oracle_mod.ORACLE_KINDS)}, got '{oracle}'")
    if episodes < 1 or 3 * episodes + 20 > MAX_EPISODE_INDEX:
        raise ValueError(f"episodes must be in [1, {(MAX_EPISODE_INDEX - 20) // 3}], got {episodes}")
    if subtasks_per_episode < 1:
        raise ValueError(f"subtasks_per_episode must be >= 1, got {subtasks_per_episode}")
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    og.episode_seed("train", seed, 0)  # validates the seed range
    cameras = list(cameras or [])
    if cameras:
        check_camera_options(cameras, og.CAMERAS, image_size, codec, "OGBench scene")
    if workers is None:
        workers = min(mp.cpu_count(), 8)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    check_output_dir(out_dir, overwrite)  # fail before spending minutes on rollouts

    dataset = f"ogbench_{env}"
    start = time.perf_counter()
    kept, attempted = collect_chains(episodes, env, seed, subtasks_per_episode, workers, oracle, progress,
                                     tuple(cameras), image_size, codec, action_noise)
    provenance = collect.provenance("data_tools.ogbench_gen", **{
        "ogbench_version": importlib.metadata.version("ogbench"),
        "mujoco_version": importlib.metadata.version("mujoco"),
        "env": f"{env}-v0",
        "oracle": oracle,
        "state_layout": state_layout,
        "action_noise": action_noise,
        "seed": seed,
        "episodes": episodes,
        "subtasks_per_episode": subtasks_per_episode,
        "max_subtask_steps": oracle_mod.MAX_SUBTASK_STEPS,
        "failure_policy": "episodes end before their first failed subtask; empty ones are dropped",
        **_summary(attempted, kept, time.perf_counter() - start),
    })
    embodiment = og.embodiment(state_layout)
    if cameras:
        provenance["render"] = render_provenance(
            "ogbench_env.make_renderer (no multisampling, shadows or reflections)", [], codec)
        embodiment["cameras"] = camera_entries(cameras, image_size, codec)
    instructions = {
        t: {"train": list(og.instructions(t, "train")), "heldout": list(og.instructions(t, "heldout"))}
        for t in og.SUBTASKS
    }
    return write_dataset(
        out_dir,
        _episodes(kept, dataset, oracle, codec, state_layout),
        embodiment=embodiment,
        dataset_name=dataset,
        tasks=list(og.SUBTASKS),
        instructions=instructions,
        provenance=provenance,
        episodes_per_shard=episodes_per_shard,
        overwrite=overwrite,
    )


# --- dit-data generate (data_tools.generate) ------------------------------------------------------------

NAME = "ogbench"
HELP = "OGBench scene-v0 play data: chains of oracle subtasks (UR5e)"


@dataclass
class Options:
    """OGBench's own generation options: `data.generate.options` of a training config, and the flags of
    `dit-data generate ogbench` (each field's metadata gives its flag and help)."""

    env: str = field(default="scene", metadata={"choices": tuple(og.ENV_NAMES), "help": "OGBench env"})
    state_layout: str = field(default="scene", metadata={
        "flag": "--state", "choices": tuple(og.STATE_LAYOUTS),
        "help": "state layout: scene (OGBench's 40-d observation), relative (+ the cube and the drawer and "
                "window handles relative to the gripper, 51-d) or proprio (the arm and gripper only, 19-d: with "
                "--cameras, the scene is seen in the images only)"})
    subtasks_per_episode: int = field(default=4, metadata={"min": 1, "help": "subtasks chained per episode"})
    oracle: str = field(default="plan", metadata={
        "choices": ("plan", "markov"),
        "help": "OGBench oracles: plan (its keyframe plans, smooth 'play' data) or markov (closed-loop)"})
    action_noise: float = field(default=0.0, metadata={
        "min": 0.0, "max": 1.0, "help": "std of Gaussian noise added to the executed actions, in [0, 1]; the demos record the oracle's "
                "own action, so they show its corrections (DART-style)"})

    def __post_init__(self) -> None:
        check_fields(self, NAME)


def add_arguments(p: Any, fixed: dict[str, Any]) -> None:
    """The options of `dit-data generate ogbench` (or of an OGBench suite: `fixed` gives its env)."""
    from data_tools.generate import add_option, add_options, add_output_options, non_negative, positive

    add_option(p, fixed, "--episodes", type=positive, required=True, help="episodes (subtask chains) to write")
    add_option(p, fixed, "--out", required=True, help="output dataset directory")
    add_option(p, fixed, "--workers", type=positive, default=None, help="worker processes (default: CPUs, <= 8)")
    add_option(p, fixed, "--seed", type=non_negative, default=0, help="dataset seed in [0, 99) (default: 0)")
    add_option(p, fixed, "--episodes-per-shard", type=positive, default=100, help="episodes per tar shard")
    add_options(p, fixed, Options)
    add_output_options(p, fixed, og.CAMERAS)


def run(args: Any) -> int:
    """`dit-data generate ogbench ...`: generate, then print one summary line."""
    from data_tools.generate import options_from_args

    def summary(prov: dict) -> str:
        return (f"{sum(prov['subtask_failures'].values())} failed subtasks: {prov['episodes_truncated']} episodes "
                f"truncated, {prov['episodes_dropped']} dropped; {prov['env_steps_per_second_per_worker']} "
                f"steps/s/worker")

    return collect.run_cli(
        args, generate_ogbench, summary, episodes=args.episodes, workers=args.workers, seed=args.seed,
        episodes_per_shard=args.episodes_per_shard, **asdict(options_from_args(Options, args)))


def from_config(root: str | Path, gen: Any) -> dict:
    """The training job's `data.generate` (a GenerateConfig): OGBench play data into `root`."""
    opts = Options(**gen.options)
    print(f"No dataset at {root}: generating OGBench {opts.env} play data ({gen.episodes} episodes of "
          f"{opts.subtasks_per_episode} subtasks, {gen.workers} workers) ...", flush=True)
    return generate_ogbench(root, episodes=gen.episodes, workers=gen.workers, seed=gen.seed,
                            cameras=gen.cameras or None, image_size=gen.image_size, codec=gen.codec, **asdict(opts))
