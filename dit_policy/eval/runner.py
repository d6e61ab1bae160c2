"""Receding-horizon rollouts of one batched policy across parallel env worker processes (MetaWorld or OGBench).

The main process owns the policy; `W` worker processes own the environments. Every replanning step the
main process stacks the observation histories of ALL active episodes into one `predict_action_chunk`
call, executes the first `Ta` actions of each chunk (one env step per action, all episodes in lock
step), then replans. An episode ends on success or after `max_steps` env steps. A policy whose
predict_action_chunk takes `generator=` (Policy: the DDIM start noise) gets one torch.Generator per episode,
seeded from the episode (`noise_seed`), so an episode's rollout is the same whichever episodes share its
batch, in whatever order, waves or task subset the evaluation runs.

Backends: the workers' envs come from the backend object the pool is made with (`dit_policy.envs.backend`:
make_env, reset, step, make_renderer; a suite's `make_backend()`), pickled into each worker. Chains: an
Episode with `chain` instructions continues after each success with the next instruction (its own
`max_steps` budget each), ending at the first failure; the backend advances its goal on the same successes.

Trajectories: with `keep_states=True` every episode keeps its states (`EpisodeResult.states`, [steps + 1, S],
the reset state first), for suites that label how an episode went (the wall suite's routes).

Cameras: a policy that declares `cameras` (and `image_size`) gets obs["images"] = {cam: uint8
[B, To, 3, h, w]} (oldest first, padded at the start with the first frame like the states); episodes
picked for recording keep every frame of one camera (`EpisodeResult.frames`). Only slots that ask for
views are rendered, and only while they are live; a state-only run renders nothing.

The env worker pool (processes, request protocol, env reuse and its memory cap): `dit_policy.eval.pool`.
"""

from __future__ import annotations

import inspect
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dit_policy.envs.backend import EnvBackend
from dit_policy.eval.embodiment import use_embodiment  # noqa: F401 - re-exported: runner.use_embodiment
from dit_policy.eval.pool import (  # noqa: F401 - re-exported: the runner's pool API
    MAX_WORKER_ENVS,
    EnvPool,
    EnvWorkerError,
    Frames,
    View,
)


class ChunkPolicy(Protocol):
    """What the runner needs from a policy (see `dit_policy.models.policy.Policy`)."""

    obs_horizon: int  # To: past observations per prediction
    action_horizon: int  # H: actions per predicted chunk
    action_exec: int  # Ta <= H: actions executed before replanning

    def predict_action_chunk(self, obs: dict[str, Any], instruction: list[str]) -> Any:
        """obs["state"] float32 [B, To, S] (oldest first) -> actions [B, H, A] in robot units.

        A policy with a non-empty `cameras` attribute (and `image_size`, default 128) also gets
        obs["images"] = {cam: uint8 [B, To, 3, image_size, image_size]}.
        """
        ...


@dataclass(frozen=True)
class Episode:
    """One evaluation episode.

    Args:
        task: the task the instruction asks for.
        seed: reset seed of the scene (`episode_seed("eval", ...)`).
        instruction: the language instruction given to the policy.
        env_task: the task whose scene is reset and whose success condition ends the episode. Equal to
            `task` except for the instruction-swap check; empty means `task`.
        chain: instructions given after `instruction`, one per further success (a chain of goals, which
            the backend's `env_task` must define); empty for a single goal.
    """

    task: str
    seed: int
    instruction: str
    env_task: str = ""
    chain: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.env_task:
            object.__setattr__(self, "env_task", self.task)


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one episode: `success` is the success condition of `env_task`'s scene (for a chain: every
    goal reached in turn); `completed` counts the goals reached in a row."""

    task: str
    env_task: str
    instruction: str
    seed: int
    success: bool
    steps: int
    frames: np.ndarray | None = field(default=None, repr=False, compare=False)  # uint8 [steps+1, h, w, 3]
    completed: int = 0
    states: np.ndarray | None = field(default=None, repr=False, compare=False)  # float32 [steps+1, S]


def _check_horizons(policy: ChunkPolicy) -> tuple[int, int, int]:
    to, h, ta = int(policy.obs_horizon), int(policy.action_horizon), int(policy.action_exec)
    if to < 1 or h < 1 or not 1 <= ta <= h:
        raise ValueError(f"policy horizons must satisfy To>=1 and 1<=Ta<=H, got To={to} H={h} Ta={ta}")
    return to, h, ta


def _chunk_to_numpy(chunk: Any, batch: int, ta: int) -> np.ndarray:
    """Policy output [B, H, A] (torch or numpy) -> the executed part float32 [B, Ta, A]."""
    arr = chunk.detach().float().cpu().numpy() if hasattr(chunk, "detach") else np.asarray(chunk, np.float32)
    if arr.ndim != 3 or arr.shape[0] != batch or arr.shape[1] < ta:
        raise ValueError(f"predict_action_chunk must return [B={batch}, H>={ta}, A], got {tuple(arr.shape)}")
    if not np.isfinite(arr[:, :ta]).all():
        raise ValueError("predict_action_chunk returned non-finite actions (NaN or inf)")
    return arr[:, :ta]


def policy_views(policy: ChunkPolicy) -> tuple[View, ...]:
    """The (camera, size) views a policy sees: `policy.cameras` at `policy.image_size` (empty: state only)."""
    cams = list(getattr(policy, "cameras", None) or [])
    if not cams:
        return ()
    size = int(getattr(policy, "image_size", 128))
    return tuple((str(c), size) for c in cams)


def _run_wave(
    policy: ChunkPolicy,
    pool: EnvPool,
    wave: Sequence[Episode],
    max_steps: int,
    on_done: Callable[[int, bool, int, np.ndarray | None, int, np.ndarray | None], None],
    record: Sequence[bool] | None = None,
    video_view: View | None = None,
    keep_states: bool = False,
) -> None:
    """Roll out `wave` concurrently, all episodes in lock step; call on_done(i, success, steps, frames,
    completed, states) per end: frames the recorded uint8 [steps + 1, h, w, 3] video of `video_view` where
    `record[i]`, else None; completed the goals reached in a row; states float32 [steps + 1, S] with
    `keep_states`, else None."""
    import torch

    to, _, ta = _check_horizons(policy)
    device = getattr(policy, "device", None)
    n = len(wave)
    pviews = policy_views(policy)
    rec = [bool(record[i]) if record is not None and video_view is not None else False for i in range(n)]
    rendering = bool(pviews) or any(rec)
    scenes = [(ep.env_task, ep.seed) for ep in wave]
    if rendering:
        slot_views = [tuple(dict.fromkeys(pviews + ((video_view,) if r else ()))) for r in rec]
        states, frames = pool.reset(scenes, slot_views)  # (n, S), per slot {(cam, size): [h, w, 3]}
    else:
        states, frames = pool.reset(scenes), None
    history = np.repeat(states[:, None], to, axis=1)  # (n, To, S): the first obs repeated To times
    traces: dict[int, list[np.ndarray]] = {i: [states[i]] for i in range(n)} if keep_states else {}
    images: dict[str, np.ndarray] = {}  # cam -> (n, To, 3, h, w), padded like the states
    if pviews:
        for cam, size in pviews:
            first = np.stack([f[(cam, size)] for f in frames]).transpose(0, 3, 1, 2)  # (n, 3, h, w)
            images[cam] = np.repeat(first[:, None], to, axis=1)
    videos: dict[int, list[np.ndarray]] = {i: [frames[i][video_view]] for i in range(n) if rec[i]}
    steps = np.zeros(n, dtype=np.int64)
    texts = [(ep.instruction, *ep.chain) for ep in wave]
    # a policy that samples (Policy's DDIM start noise) gets one generator per episode, seeded by the episode:
    # its draws then depend on neither the batch it shares nor the order, waves or subset of the evaluation
    gens = [torch.Generator().manual_seed(noise_seed(ep)) for ep in wave] if takes_generator(policy) else None
    # per-episode frame features: a frame seen by the previous chunk call is not encoded again (Policy)
    fcache = None
    if pviews and takes_argument(policy, "feature_cache"):
        from dit_policy.models.rollout import FrameFeatureCache

        fcache = FrameFeatureCache()
    stage = np.zeros(n, dtype=np.int64)  # goals reached so far (index of the current instruction)
    stage_start = np.zeros(n, dtype=np.int64)  # steps[i] when the current goal was given
    active = np.arange(n)
    chunk_slots, chunk = active, np.empty((0, ta, 0), np.float32)
    t = 0
    while active.size:
        if t % ta == 0:  # replan: one batched call for every active episode
            obs_state = torch.from_numpy(np.ascontiguousarray(history[active]))  # (B, To, S)
            obs_images = {cam: torch.from_numpy(np.ascontiguousarray(x[active])) for cam, x in images.items()}
            if isinstance(device, (str, torch.device)):
                obs_state = obs_state.to(device)
                obs_images = {cam: x.to(device) for cam, x in obs_images.items()}
            obs: dict[str, Any] = {"state": obs_state}
            if obs_images:
                obs["images"] = obs_images  # {cam: uint8 (B, To, 3, h, w)}
            with torch.inference_mode():
                prompts = [texts[i][stage[i]] for i in active]
                extra: dict[str, Any] = {}
                if fcache is not None:  # key of history frame j: (slot, env step of the frame), padded like it
                    extra = {"feature_cache": fcache, "frame_keys": [
                        [(int(i), max(0, int(steps[i]) - to + 1 + j)) for j in range(to)] for i in active]}
                if gens is None:
                    out = policy.predict_action_chunk(obs, prompts, **extra)
                else:
                    out = policy.predict_action_chunk(obs, prompts, generator=[gens[i] for i in active], **extra)
            chunk_slots, chunk = active, _chunk_to_numpy(out, active.size, ta)  # (B, Ta, A)
        rows = np.searchsorted(chunk_slots, active)  # active is an ordered subset of chunk_slots
        if rendering:
            new_states, success, frames = pool.step(active.tolist(), chunk[rows, t % ta], frames=True)
        else:
            new_states, success = pool.step(
                active.tolist(), chunk[rows, t % ta]
            )  # (n_active, S), (n_active,)
        history[active] = np.concatenate([history[active, 1:], new_states[:, None]], axis=1)  # (n_a, To, S)
        if keep_states:
            for j, i in enumerate(active):
                traces[int(i)].append(new_states[j])
        for cam, size in pviews:
            new = np.stack([f[(cam, size)] for f in frames]).transpose(0, 3, 1, 2)  # (n_a, 3, h, w)
            images[cam][active] = np.concatenate([images[cam][active, 1:], new[:, None]], axis=1)
        if videos:
            for j, i in enumerate(active):
                if i in videos:
                    videos[i].append(frames[j][video_view])
        steps[active] += 1
        stage[active] += success
        final = stage[active] >= np.array([len(texts[i]) for i in active])
        stage_start[active[success & ~final]] = steps[active[success & ~final]]
        done = (success & final) | (steps[active] - stage_start[active] >= max_steps)
        for i, ok in zip(active[done], success[done]):
            video = videos.pop(int(i), None)
            trace = traces.pop(int(i), None)
            on_done(
                int(i),
                bool(ok),
                int(steps[i]),
                np.stack(video) if video is not None else None,
                int(stage[i]),
                np.stack(trace) if trace is not None else None,  # (steps + 1, S)
            )
        active = active[~done]
        t += 1


def noise_seed(ep: Episode) -> int:
    """The seed of an episode's sampling noise, from its reset seed and its tasks (32 bits: torch's CPU
    generator keeps only the low 32 bits of a seed)."""
    return zlib.crc32(f"{ep.seed}|{ep.task}|{ep.env_task}".encode())


def takes_generator(policy: ChunkPolicy) -> bool:
    """Whether the policy's predict_action_chunk accepts `generator=` (Policy does; the expert does not)."""
    return takes_argument(policy, "generator")


def takes_argument(policy: ChunkPolicy, name: str) -> bool:
    """Whether the policy's predict_action_chunk accepts the keyword `name`."""
    try:
        return name in inspect.signature(policy.predict_action_chunk).parameters
    except (TypeError, ValueError):
        return False


def run_episodes(
    policy: ChunkPolicy,
    episodes: Sequence[Episode],
    *,
    pool: EnvPool | None = None,
    workers: int = 2,
    max_concurrent: int | None = None,
    max_steps: int,
    progress: bool = False,
    desc: str = "episodes",
    record: Sequence[bool] | None = None,
    video_view: View | None = None,
    backend: EnvBackend | None = None,
    keep_states: bool = False,
    on_result: Callable[[int, EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Evaluate `policy` on `episodes` with receding-horizon control. Results are in `episodes` order.

    Args:
        policy: object with obs_horizon / action_horizon / action_exec and predict_action_chunk.
        episodes: what to run; all run concurrently unless `max_concurrent` splits them into waves.
        pool: env workers to use (kept open by the caller); if None a pool of `workers` is made and closed.
        workers: worker processes when `pool` is None.
        max_concurrent: the most episodes in flight at once (one wave), None for all.
        max_steps: env steps after which an unsuccessful episode ends (per goal of a chain); a suite's
            `max_steps`.
        progress: show a tqdm bar of finished episodes.
        desc: label of the progress bar.
        record: per episode, whether to keep its video (`EpisodeResult.frames`, uint8 [steps + 1, h, w, 3]).
        video_view: (camera, size) of the recorded videos; needed when `record` marks any episode.
        backend: env backend of the pool made when `pool` is None (a suite's `make_backend()`).
        keep_states: keep every episode's states (`EpisodeResult.states`, float32 [steps + 1, S]).
        on_result: called as on_result(j, result) the moment episode `episodes[j]` ends (e.g. to save
            it, so an interrupted evaluation can resume).
    """
    _check_horizons(policy)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if max_concurrent is not None and max_concurrent < 1:
        raise ValueError(f"max_concurrent must be >= 1 or None, got {max_concurrent}")
    if record is not None and len(record) != len(episodes):
        raise ValueError(f"record has {len(record)} entries for {len(episodes)} episodes")
    if record is not None and any(record) and video_view is None:
        raise ValueError("video_view (camera, size) is needed to record episodes")
    if pool is None:
        if backend is None:
            raise ValueError("run_episodes needs a pool or a backend (a suite's make_backend())")
        with EnvPool(workers, backend=backend) as own_pool:
            return run_episodes(
                policy,
                episodes,
                pool=own_pool,
                max_concurrent=max_concurrent,
                max_steps=max_steps,
                progress=progress,
                desc=desc,
                record=record,
                video_view=video_view,
                keep_states=keep_states,
                on_result=on_result,
            )
    from tqdm.auto import tqdm

    results: list[EpisodeResult | None] = [None] * len(episodes)
    size = max_concurrent or max(len(episodes), 1)
    with tqdm(total=len(episodes), desc=desc, unit="ep", disable=not progress, dynamic_ncols=True) as bar:
        for start in range(0, len(episodes), size):
            wave = episodes[start : start + size]

            def on_done(
                i: int,
                ok: bool,
                n_steps: int,
                frames: np.ndarray | None,
                completed: int,
                states: np.ndarray | None,
                wave: Sequence[Episode] = wave,
                start: int = start,
            ) -> None:
                ep = wave[i]
                results[start + i] = EpisodeResult(
                    ep.task, ep.env_task, ep.instruction, ep.seed, ok, n_steps, frames, completed, states
                )
                if on_result is not None:
                    on_result(start + i, results[start + i])
                bar.update(1)

            wave_record = record[start : start + size] if record is not None else None
            _run_wave(policy, pool, wave, max_steps, on_done, wave_record, video_view, keep_states)
    return [r for r in results if r is not None]
