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

Worker protocol (one `Pipe` per worker, request -> reply, replies are `("ok", payload)` or
`("error", traceback_text)`):
  ("reset", [(slot, env_task, seed, views), ...]) -> (states float32 [n, S], frames) in request order
  ("step",  (slots: list[int], actions [n, A]))   -> (states float32 [n, S], success bool [n], frames)
  ("close", None)                                 -> worker exits
`views` is a tuple of (camera, size) pairs the slot renders after its reset and after every step (empty:
none; a 3-tuple item means none). `frames` is None when no slot of the request has views, else a list in
request order of None or {(camera, size): uint8 [size, size, 3]} (upright).
Slot `i` of a wave lives on worker `i % W`. A worker keeps a pool of envs per task: a reset releases
every env it holds back into its task's pool and re-assigns, so envs are built once (by `make_env`) and
reused across episodes, waves and evaluations that share an `EnvPool`; an env's renderers (one OpenGL
context per size) are built on first use and closed when the env is next assigned without views.
"""

from __future__ import annotations

import inspect
import multiprocessing as mp
import pickle
import signal
import traceback
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any, Protocol

import numpy as np

from dit_policy.envs.backend import EnvBackend
from dit_policy.eval.embodiment import use_embodiment  # noqa: F401 - re-exported: runner.use_embodiment

View = tuple[str, int]  # (camera, size)
Frames = dict[View, np.ndarray]  # (camera, size) -> uint8 [size, size, 3]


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


class EnvWorkerError(RuntimeError):
    """An env worker process raised, died, or stopped answering."""


class _Views:
    """The renderers of one env, one per image size, and the views its slot asked for."""

    def __init__(self) -> None:
        self.renderers: dict[tuple[int, tuple[str, ...]], Any] = {}  # (size, cameras) -> CameraRenderer
        self.views: tuple[View, ...] = ()

    def set(self, env: Any, views: tuple[View, ...], make_renderer: Callable[..., Any]) -> None:
        self.views = tuple((str(c), int(s)) for c, s in views)
        wanted: dict[int, list[str]] = {}
        for cam, size in self.views:
            wanted.setdefault(size, []).append(cam)
        keys = {(size, tuple(cams)) for size, cams in wanted.items()}
        for key in [k for k in self.renderers if k not in keys]:
            self.renderers.pop(key).close()
        for size, cams in keys:
            if (size, cams) not in self.renderers:
                self.renderers[(size, cams)] = make_renderer(env, list(cams), size)

    def render(self) -> Frames | None:
        if not self.views:
            return None
        out: Frames = {}
        for (size, _), renderer in self.renderers.items():
            for cam, img in renderer.render().items():
                out[(cam, size)] = img
        return out


def _worker_main(conn: Connection, backend: EnvBackend) -> None:
    """Env worker loop: serve reset/step requests until "close", EOF, or an error (reported, then exit)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and shuts us down
    free: dict[str, list[Any]] = {}  # env kind -> idle envs
    held: dict[int, tuple[str, Any]] = {}  # slot -> (env kind, env)
    views: dict[int, _Views] = {}  # id(env) -> its renderers (envs live as long as the worker)

    def frames_of(slots: list[int]) -> list[Frames | None] | None:
        out = [views[id(held[s][1])].render() if id(held[s][1]) in views else None for s in slots]
        return out if any(f is not None for f in out) else None

    try:
        be = backend
        make_env, reset, step = be.make_env, be.reset, be.step
        # envs are reused across tasks of one kind (a backend with `env_kind`: OGBench's subtasks all share one
        # scene, re-aimed by `retarget`); without it every task is its own kind (MetaWorld's envs differ)
        kind_of = getattr(be, "env_kind", lambda task: task)
        retarget = getattr(be, "retarget", None)
        while True:
            try:
                cmd, payload = conn.recv()
            except EOFError:  # parent went away
                return
            if cmd == "close":
                return
            if cmd == "reset":
                for kind, env in held.values():
                    free.setdefault(kind, []).append(env)
                held.clear()
                states = []
                for slot, task, seed, *rest in payload:
                    kind = kind_of(task)
                    idle = free.get(kind)
                    if idle:
                        env = idle.pop()
                        if retarget is not None:
                            retarget(env, task)
                    else:
                        env = make_env(task)
                    held[slot] = (kind, env)
                    states.append(reset(env, seed))
                    slot_views = tuple(rest[0]) if rest else ()
                    if slot_views or id(env) in views:
                        views.setdefault(id(env), _Views()).set(env, slot_views, be.make_renderer)
                frames = frames_of([item[0] for item in payload])
                conn.send(("ok", (np.stack(states) if states else np.zeros((0, 0), np.float32), frames)))
            elif cmd == "step":
                slots, actions = payload
                out = [step(held[s][1], a) for s, a in zip(slots, actions)]
                states = np.stack([o[0] for o in out]) if out else np.zeros((0, 0), np.float32)
                success = np.array([o[1] for o in out], dtype=bool)
                conn.send(("ok", (states, success, frames_of(list(slots)))))
            else:
                raise ValueError(f"unknown env worker command '{cmd}'")
    except BaseException:
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        conn.close()


class EnvPool:
    """`workers` env processes serving batched reset/step requests. Use as a context manager.

    Args:
        workers: number of worker processes (>= 1).
        start_method: "spawn" or "forkserver" (never fork: the main process may hold torch threads).
        timeout_s: how long to wait for one reply before declaring a worker hung.
        backend: the backend object the workers build their envs with (`dit_policy.envs.backend`, e.g. a
            suite's `make_backend()`); pickled into each worker.
    """

    def __init__(
        self,
        workers: int = 2,
        *,
        backend: EnvBackend,
        start_method: str = "spawn",
        timeout_s: float = 600.0,
    ) -> None:
        if isinstance(backend, str) or not isinstance(backend, EnvBackend):
            raise TypeError(f"backend must be an env backend object (make_env, reset, step, make_renderer), "
                            f"got {backend!r}; take it from a suite: get_suite(name).make_backend()")
        try:
            pickle.dumps(backend)
        except Exception as e:  # noqa: BLE001 - any pickling failure means the workers cannot receive it
            raise TypeError(f"backend {type(backend).__name__} must be picklable (it is sent to the env "
                            f"worker processes): {type(e).__name__}: {e}") from None
        self.backend = backend
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(f"start_method must be 'spawn' or 'forkserver', got '{start_method}'")
        self.timeout_s = timeout_s
        ctx = mp.get_context(start_method)
        self._conns: list[Connection] = []
        self._procs: list[BaseProcess] = []
        try:
            for i in range(workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker_main, args=(child, backend), name=f"dit-eval-env-{i}", daemon=True
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
        except BaseException:
            self.close()
            raise

    @property
    def workers(self) -> int:
        return len(self._procs)

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Ask workers to exit, join them (terminating any that hang) and close the pipes."""
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []

    def _recv(self, i: int) -> Any:
        conn, proc = self._conns[i], self._procs[i]
        ready = wait([conn, proc.sentinel], timeout=self.timeout_s)
        if conn in ready:
            try:
                status, payload = conn.recv()
            except EOFError:
                raise EnvWorkerError(f"env worker {i} died (exit code {proc.exitcode})") from None
            if status == "error":
                raise EnvWorkerError(f"env worker {i} failed:\n{payload}")
            return payload
        if ready:
            proc.join(timeout=1)
            raise EnvWorkerError(f"env worker {i} died (exit code {proc.exitcode})")
        raise EnvWorkerError(f"env worker {i} gave no reply within {self.timeout_s:.0f} s")

    def _request(self, cmd: str, parts: list[Any]) -> list[Any]:
        """Send `parts[i]` to worker i (all first, so they work in parallel), then collect the replies."""
        for i, part in enumerate(parts):
            try:
                self._conns[i].send((cmd, part))
            except (BrokenPipeError, OSError):
                raise EnvWorkerError(f"env worker {i} died (exit code {self._procs[i].exitcode})") from None
        return [self._recv(i) for i in range(len(parts))]

    def reset(self, scenes: Sequence[tuple[str, int]], views: Sequence[Sequence[View]] | None = None) -> Any:
        """Reset slot i to scene `scenes[i] = (env_task, seed)`. Returns states float32 [N, S].

        With `views` (per slot, (camera, size) pairs; empty for none) slot i renders `views[i]` after this
        reset and after every step until its next reset, and the return is (states, frames): frames[i] is
        None or {(camera, size): uint8 [size, size, 3]}.
        """
        w = self.workers
        slot_views = [tuple(v) for v in views] if views is not None else [()] * len(scenes)
        if len(slot_views) != len(scenes):
            raise ValueError(f"{len(slot_views)} views for {len(scenes)} scenes")
        parts = [[(s, *scenes[s], slot_views[s]) for s in range(i, len(scenes), w)] for i in range(w)]
        replies = self._request("reset", parts)
        states: list[np.ndarray] = [np.empty(0)] * len(scenes)
        frames: list[Frames | None] = [None] * len(scenes)
        for part, (st, fr) in zip(parts, replies):
            for j, item in enumerate(part):
                states[item[0]] = st[j]
                frames[item[0]] = fr[j] if fr is not None else None
        return (np.stack(states), frames) if views is not None else np.stack(states)  # (N, S)

    def step(self, slots: Sequence[int], actions: np.ndarray, frames: bool = False) -> Any:
        """Step slots[j] with actions[j] ([n, A]). Returns (states float32 [n, S], success bool [n]).

        With `frames=True` also the rendered views of each slot (see `reset`): (states, success, frames).
        """
        w = self.workers
        idx = [[j for j, s in enumerate(slots) if s % w == i] for i in range(w)]
        parts = [([slots[j] for j in js], actions[js]) for js in idx]
        replies = self._request("step", parts)
        states = np.empty((len(slots), 0), np.float32)
        success = np.zeros(len(slots), dtype=bool)
        out_frames: list[Frames | None] = [None] * len(slots)
        for js, (st, ok, fr) in zip(idx, replies):
            if not js:
                continue
            if states.shape[1] == 0:
                states = np.empty((len(slots), st.shape[1]), np.float32)
            states[js] = st
            success[js] = ok
            if fr is not None:
                for j, f in zip(js, fr):
                    out_frames[j] = f
        return (states, success, out_frames) if frames else (states, success)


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
                if gens is None:
                    out = policy.predict_action_chunk(obs, prompts)
                else:
                    out = policy.predict_action_chunk(obs, prompts, generator=[gens[i] for i in active])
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
    try:
        return "generator" in inspect.signature(policy.predict_action_chunk).parameters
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
                bar.update(1)

            wave_record = record[start : start + size] if record is not None else None
            _run_wave(policy, pool, wave, max_steps, on_done, wave_record, video_view, keep_states)
    return [r for r in results if r is not None]
