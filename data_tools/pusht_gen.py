"""Scripted-expert PushT demonstrations (`dit_policy.envs.pusht_expert`), written as episode shards.

    dit-data generate pusht --episodes 500 --workers 2 --out data/pusht [--state pose] [--cameras top]

Demo attempt i runs the push planner from reset seed `pusht_env.episode_seed("train", seed, i)` (every
evaluation seed lies above them) until success (coverage >= 0.95) plus `extra_steps` (20: the expert goes on
refining), or 300 steps; failed
attempts are dropped and counted, and the first `episodes` successful ones are kept, in attempt order. A
rollout depends only on its seed, so the output is the same for any number of workers.

Per-episode metadata: the reset seed, the success step, the maximum coverage and the route (which side of the
T the agent first pushed, `pusht_env.classify_route`); the manifest's provenance gives the routes' counts and
normalized entropy, to compare with a policy's rollouts (`report["pusht"]["routes"]`).

States: `pusht_env.embodiment(state)`: "keypoints" (default; the agent and the T's 8 corners, 18-D) or "pose"
(5-D, Diffusion Policy's zarr layout). Actions: the commanded agent position (px). Camera "top" (rendered
before each action, frame t shows state t) at --image-size (96 for Diffusion Policy's pixel setting).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from data_tools import collect
from data_tools.collect import collect_until, first_kept
from data_tools.shards import Episode, camera_entries, check_output_dir, worker_pool, write_dataset
from dit_policy.data import codecs
from dit_policy.data.generators import check_fields
from dit_policy.envs import pusht_env as pe

NAME = "pusht"
HELP = "PushT push-planner expert (gym-pusht; state, optional top camera)"
INSTRUCTION_SUITE = "pusht"
_CHUNK = 25  # attempts per work item
# steps recorded after the first success: the expert keeps raising the coverage (0.978 on average against 0.95
# at the first success), so the demos show the T settled with a margin, not just over the threshold
EXTRA_STEPS = 20


def _run_chunk(work: tuple) -> list[dict[str, Any]]:
    """Worker: attempts [start, start + n) -> one record each (arrays only for successes)."""
    from dit_policy.envs import pusht_expert as px

    seed, start, n, layout, extra_steps, cameras, size, codec = work
    env = pe.make_env()
    renderer = pe.PushTRenderer(env, list(cameras), size) if cameras else None
    out = []
    for attempt in range(start, start + n):
        s = pe.episode_seed("train", seed, attempt)
        r = px.rollout(env, s, layout, extra_steps=extra_steps, renderer=renderer)
        ok = r["success_step"] is not None
        rec = {"attempt": attempt, "seed": s, "success_step": r["success_step"], "max_coverage": r["max_coverage"],
               "route": pe.classify_route(r["state"]) if ok else None}
        if ok:
            rec.update(state=r["state"], action=r["action"],
                       frames={c: codecs.encode_frames(v, codec) for c, v in r["frames"].items()})
        out.append(rec)
    env.close()
    return out


def _episodes(kept: list[dict], instructions: tuple[str, ...], embodiment: dict, codec: str) -> Iterator[Episode]:
    for k, r in enumerate(kept):
        text = instructions[k % len(instructions)]
        n = len(r["state"])
        meta = {"dataset": "pusht", "embodiment": embodiment["name"], "task": pe.TASK, "instruction": text,
                "segments": [{"start": 0, "end": n, "instruction": text}], "fps": embodiment["fps"], "length": n,
                "seed": r["seed"], "episode": r["attempt"], "success_step": r["success_step"],
                "max_coverage": r["max_coverage"], "mode": r["route"]}
        extras = {codecs.file_name(cam, codec): data for cam, data in r["frames"].items()}
        yield Episode(key=f"{pe.TASK}__{r['attempt']:05d}", meta=meta, state=r["state"], action=r["action"],
                      extras=extras)


def generate_pusht(out_dir: str | Path, episodes: int = 200, workers: int = 2, seed: int = 0,
                   state: str = pe.DEFAULT_LAYOUT, extra_steps: int = EXTRA_STEPS, cameras: list[str] | None = None,
                   image_size: int = pe.IMAGE_SIZE, codec: str = codecs.DEFAULT_CODEC, episodes_per_shard: int = 100,
                   overwrite: bool = False, progress: bool = True) -> dict:
    """Generate `episodes` successful expert demos into `out_dir`; return the manifest written."""
    from tqdm import tqdm

    from dit_policy.eval.suites import get_suite

    if not 1 <= episodes <= 50_000:
        raise ValueError(f"episodes must be in [1, 50000], got {episodes}")
    if extra_steps < 0 or workers < 1 or episodes_per_shard < 1:
        raise ValueError("extra_steps must be >= 0, workers and episodes_per_shard >= 1")
    pe.episode_seed("train", seed, 0)  # checks the seed range
    pe.check_layout(state)
    cameras = list(cameras or [])
    bad = [c for c in cameras if c not in pe.CAMERAS]
    if bad or len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras must be distinct PushT cameras {list(pe.CAMERAS)}, got {cameras}")
    if cameras and not 16 <= image_size <= 1024:
        raise ValueError(f"image_size must be in [16, 1024], got {image_size}")
    pe.make_env().close()  # ImportError naming the extra, before any worker starts
    check_output_dir(out_dir, overwrite)
    cap = min(2 * episodes + 50, pe.TRAIN_SEEDS_PER_SLOT)
    start_time = time.perf_counter()
    succeeded = lambda r: r["success_step"] is not None  # noqa: E731
    pool = worker_pool(workers, ["data_tools.pusht_gen"]) if workers > 1 else None
    try:
        with tqdm(total=0, desc="pusht demos", unit="ep", disable=not progress) as bar:
            done = collect_until(
                [None], episodes, cap, _CHUNK,
                lambda _, start, stop: (seed, start, stop - start, state, extra_steps, tuple(cameras), image_size,
                                        codec),
                _run_chunk, lambda r: (None, r["attempt"]), succeeded,
                lambda _, have, tried: f"the PushT expert succeeded only {have} times in {tried} attempts; "
                                       f"need {episodes}",
                pool, bar, ("failed", lambda r: not succeeded(r)))
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    kept, tried = first_kept(done[None], episodes, succeeded)
    failed = [r["seed"] for r in tried if not succeeded(r)]
    routes = [r["route"] for r in kept]
    embodiment = pe.embodiment(state)
    if cameras:
        embodiment["cameras"] = camera_entries(cameras, image_size, codec)
    train, heldout = get_suite(INSTRUCTION_SUITE).instructions(pe.TASK)
    provenance = collect.provenance(
        "data_tools.pusht_gen", **{"state": state, "seed": seed, "episodes": episodes, "extra_steps": extra_steps, "max_episode_steps": pe.MAX_STEPS,
        "demo_starts": f"gym-pusht reset seeds [{pe.episode_seed('train', seed, 0)}, ...) (eval: >= {pe.EVAL_SEED_BASE})",
        "failed_episodes": {pe.TASK: len(failed)}, "failed_seeds": failed,
        "routes": {lab: routes.count(lab) for lab in pe.ROUTE_LABELS}, "route_entropy": pe.route_entropy(routes),
        "mean_length": float(np.mean([len(r["state"]) for r in kept])),
        "generation_s": round(time.perf_counter() - start_time, 1), "workers": workers})
    if cameras:
        provenance["render"] = {"renderer": "gym-pusht pygame drawing (PushTRenderer)", "codec_opts":
                                codecs.DEFAULT_OPTS[codec]}
    instructions = {pe.TASK: {"train": list(train), "heldout": list(heldout)}}
    return write_dataset(out_dir, _episodes(kept, train, embodiment, codec), embodiment=embodiment,
                         dataset_name="pusht", tasks=[pe.TASK], instructions=instructions, provenance=provenance,
                         episodes_per_shard=episodes_per_shard, overwrite=overwrite)


# --- dit-data generate (data_tools.generate) ------------------------------------------------------------


@dataclass
class Options:
    """PushT's own generation options: `data.generate.options` of a training config, and the flags of
    `dit-data generate pusht` (each field's metadata gives its flag and help)."""

    state_layout: str = field(default=pe.DEFAULT_LAYOUT, metadata={
        "flag": "--state", "choices": tuple(pe.STATE_LAYOUTS),
        "help": "state layout: keypoints (agent + the T's 8 corners, 18-D) or pose (5-D, as Diffusion "
                "Policy's zarr)"})
    extra_steps: int = field(default=EXTRA_STEPS, metadata={
        "min": 0, "help": "steps recorded after the first success, the expert refining on"})

    def __post_init__(self) -> None:
        check_fields(self, NAME)


def add_arguments(p: Any, fixed: dict[str, Any]) -> None:
    """The options of `dit-data generate pusht`."""
    from data_tools.generate import add_option, add_options, add_output_options, non_negative, positive

    add_option(p, fixed, "--episodes", type=positive, required=True, help="successful demos to write")
    add_option(p, fixed, "--out", required=True, help="output dataset directory")
    add_option(p, fixed, "--workers", type=positive, default=2, help="worker processes (default: 2)")
    add_option(p, fixed, "--seed", type=non_negative, default=0, help="dataset seed in [0, 100) (default: 0)")
    add_option(p, fixed, "--episodes-per-shard", type=positive, default=100, help="episodes per tar shard")
    add_options(p, fixed, Options)
    add_output_options(p, fixed, pe.CAMERAS, example="top")


def run(args: Any) -> int:
    """`dit-data generate pusht ...`: generate, then print one summary line."""
    from data_tools.generate import options_from_args

    opts = options_from_args(Options, args)
    return collect.run_cli(
        args, generate_pusht,
        lambda prov: f"{prov['failed_episodes'][pe.TASK]} failed rollouts dropped; routes {prov['routes']}, "
                     f"entropy {prov['route_entropy']:.2f}",
        episodes=args.episodes, workers=args.workers, seed=args.seed, state=opts.state_layout,
        extra_steps=opts.extra_steps, episodes_per_shard=args.episodes_per_shard)


def from_config(root: str | Path, gen: Any) -> dict:
    """The training job's `data.generate` (a GenerateConfig): `gen.episodes` PushT demos into `root`."""
    opts = Options(**gen.options)
    print(f"No dataset at {root}: generating {gen.episodes} PushT demos ...", flush=True)
    return generate_pusht(root, episodes=gen.episodes, workers=gen.workers, seed=gen.seed,
                          state=opts.state_layout, extra_steps=opts.extra_steps, cameras=gen.cameras or None,
                          image_size=gen.image_size, codec=gen.codec)
