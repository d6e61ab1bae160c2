"""The env worker pool of the eval runner: `W` processes, each owning envs built by one backend object.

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
context per size) are built on first use and closed when the env is next assigned without views. A worker
holding more than `MAX_WORKER_ENVS` envs drops, at a reset, the idle envs of tasks that reset does not use
(a many-task suite run in waves, e.g. MT50: ~23 MB per MetaWorld env), so memory follows the wave size.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from dit_policy.envs.backend import EnvBackend
from dit_policy.errors import ReportedError

MAX_WORKER_ENVS = 64  # envs (idle + the reset's) past which a worker drops idle envs of unused tasks

View = tuple[str, int]  # (camera, size)
Frames = dict[View, np.ndarray]  # (camera, size) -> uint8 [size, size, 3]


class EnvWorkerError(ReportedError):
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

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()
        self.renderers.clear()

    def render(self) -> Frames | None:
        if not self.views:
            return None
        out: Frames = {}
        for (size, _), renderer in self.renderers.items():
            for cam, img in renderer.render().items():
                out[(cam, size)] = img
        return out


def _drop_unused(free: dict[str, list[Any]], kinds: set[str], needed: int, views: dict[int, Any]) -> None:
    """Close idle envs of kinds not in `kinds` while the worker would hold more than MAX_WORKER_ENVS."""
    total = sum(map(len, free.values()))
    for kind in [k for k in free if k not in kinds]:
        if total <= MAX_WORKER_ENVS - needed:
            return
        for env in free.pop(kind):
            renderers = views.pop(id(env), None)
            if renderers is not None:
                renderers.close()
            close = getattr(env, "close", None)  # the backend protocol does not require one
            if close is not None:
                close()
            total -= 1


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
                _drop_unused(free, {kind_of(item[1]) for item in payload}, len(payload), views)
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
