"""Receding-horizon rollouts of one batched policy across parallel MetaWorld env worker processes.

The main process owns the policy; `W` worker processes own the environments. Every replanning step the
main process stacks the observation histories of ALL active episodes into one `predict_action_chunk`
call, executes the first `Ta` actions of each chunk (one env step per action, all episodes in lock
step), then replans. An episode ends on success or after `max_steps` env steps.

Worker protocol (one `Pipe` per worker, request -> reply, replies are `("ok", payload)` or
`("error", traceback_text)`):
  ("reset", [(slot, env_task, seed), ...])   -> states float32 [n, S] in request order
  ("step",  (slots: list[int], actions [n, A])) -> (states float32 [n, S], success bool [n])
  ("close", None)                             -> worker exits
Slot `i` of a wave lives on worker `i % W`. A worker keeps a pool of envs per task: a reset releases
every env it holds back into its task's pool and re-assigns, so envs are built once (by `make_env`) and
reused across episodes, waves and evaluations that share an `EnvPool`.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any, Protocol

import numpy as np

from dit_policy.envs.metaworld_env import MAX_EPISODE_STEPS, make_env, reset, step


class ChunkPolicy(Protocol):
    """What the runner needs from a policy (see `dit_policy.models.policy.Policy`)."""

    obs_horizon: int  # To: past observations per prediction
    action_horizon: int  # H: actions per predicted chunk
    action_exec: int  # Ta <= H: actions executed before replanning

    def predict_action_chunk(self, obs: dict[str, Any], instruction: list[str]) -> Any:
        """obs["state"] float32 [B, To, S] (oldest first) -> actions [B, H, A] in robot units."""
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
    """

    task: str
    seed: int
    instruction: str
    env_task: str = ""

    def __post_init__(self) -> None:
        if not self.env_task:
            object.__setattr__(self, "env_task", self.task)


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one episode: `success` is the success condition of `env_task`'s scene."""

    task: str
    env_task: str
    instruction: str
    seed: int
    success: bool
    steps: int


class EnvWorkerError(RuntimeError):
    """An env worker process raised, died, or stopped answering."""


def _worker_main(conn: Connection) -> None:
    """Env worker loop: serve reset/step requests until "close", EOF, or an error (reported, then exit)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and shuts us down
    free: dict[str, list[Any]] = {}  # task -> idle envs
    held: dict[int, tuple[str, Any]] = {}  # slot -> (task, env)
    try:
        while True:
            try:
                cmd, payload = conn.recv()
            except EOFError:  # parent went away
                return
            if cmd == "close":
                return
            if cmd == "reset":
                for task, env in held.values():
                    free.setdefault(task, []).append(env)
                held.clear()
                states = []
                for slot, task, seed in payload:
                    idle = free.get(task)
                    env = idle.pop() if idle else make_env(task)
                    held[slot] = (task, env)
                    states.append(reset(env, seed))
                conn.send(("ok", np.stack(states) if states else np.zeros((0, 0), np.float32)))
            elif cmd == "step":
                slots, actions = payload
                out = [step(held[s][1], a) for s, a in zip(slots, actions)]
                states = np.stack([o[0] for o in out]) if out else np.zeros((0, 0), np.float32)
                conn.send(("ok", (states, np.array([o[1] for o in out], dtype=bool))))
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
    """

    def __init__(self, workers: int = 2, start_method: str = "spawn", timeout_s: float = 600.0) -> None:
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
                proc = ctx.Process(target=_worker_main, args=(child,), name=f"dit-eval-env-{i}", daemon=True)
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

    def reset(self, scenes: Sequence[tuple[str, int]]) -> np.ndarray:
        """Reset slot i to scene `scenes[i] = (env_task, seed)`. Returns states float32 [N, S]."""
        w = self.workers
        parts = [[(s, *scenes[s]) for s in range(i, len(scenes), w)] for i in range(w)]
        replies = self._request("reset", parts)
        states: list[np.ndarray] = [np.empty(0)] * len(scenes)
        for part, reply in zip(parts, replies):
            for (slot, _, _), state in zip(part, reply):
                states[slot] = state
        return np.stack(states)  # (N, S)

    def step(self, slots: Sequence[int], actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step slots[j] with actions[j] ([n, A]). Returns (states float32 [n, S], success bool [n])."""
        w = self.workers
        idx = [[j for j, s in enumerate(slots) if s % w == i] for i in range(w)]
        parts = [([slots[j] for j in js], actions[js]) for js in idx]
        replies = self._request("step", parts)
        states = np.empty((len(slots), 0), np.float32)
        success = np.zeros(len(slots), dtype=bool)
        for js, (st, ok) in zip(idx, replies):
            if not js:
                continue
            if states.shape[1] == 0:
                states = np.empty((len(slots), st.shape[1]), np.float32)
            states[js] = st
            success[js] = ok
        return states, success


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


def _run_wave(
    policy: ChunkPolicy,
    pool: EnvPool,
    wave: Sequence[Episode],
    max_steps: int,
    on_done: Callable[[int, bool, int], None],
) -> None:
    """Roll out `wave` concurrently, all episodes in lock step; call on_done(i, success, steps) per end."""
    import torch

    to, _, ta = _check_horizons(policy)
    device = getattr(policy, "device", None)
    n = len(wave)
    states = pool.reset([(ep.env_task, ep.seed) for ep in wave])  # (n, S)
    history = np.repeat(states[:, None], to, axis=1)  # (n, To, S): the first obs repeated To times
    steps = np.zeros(n, dtype=np.int64)
    active = np.arange(n)
    chunk_slots, chunk = active, np.empty((0, ta, 0), np.float32)
    t = 0
    while active.size:
        if t % ta == 0:  # replan: one batched call for every active episode
            obs_state = torch.from_numpy(np.ascontiguousarray(history[active]))  # (B, To, S)
            if isinstance(device, (str, torch.device)):
                obs_state = obs_state.to(device)
            with torch.inference_mode():
                out = policy.predict_action_chunk({"state": obs_state}, [wave[i].instruction for i in active])
            chunk_slots, chunk = active, _chunk_to_numpy(out, active.size, ta)  # (B, Ta, A)
        rows = np.searchsorted(chunk_slots, active)  # active is an ordered subset of chunk_slots
        new_states, success = pool.step(active.tolist(), chunk[rows, t % ta])  # (n_active, S), (n_active,)
        history[active] = np.concatenate([history[active, 1:], new_states[:, None]], axis=1)  # (n_a, To, S)
        steps[active] += 1
        done = success | (steps[active] >= max_steps)
        for i, ok in zip(active[done], success[done]):
            on_done(int(i), bool(ok), int(steps[i]))
        active = active[~done]
        t += 1


def run_episodes(
    policy: ChunkPolicy,
    episodes: Sequence[Episode],
    *,
    pool: EnvPool | None = None,
    workers: int = 2,
    max_concurrent: int | None = None,
    max_steps: int = MAX_EPISODE_STEPS,
    progress: bool = False,
    desc: str = "episodes",
) -> list[EpisodeResult]:
    """Evaluate `policy` on `episodes` with receding-horizon control. Results are in `episodes` order.

    Args:
        policy: object with obs_horizon / action_horizon / action_exec and predict_action_chunk.
        episodes: what to run; all run concurrently unless `max_concurrent` splits them into waves.
        pool: env workers to use (kept open by the caller); if None a pool of `workers` is made and closed.
        workers: worker processes when `pool` is None.
        max_concurrent: the most episodes in flight at once (one wave), None for all.
        max_steps: env steps after which an unsuccessful episode ends.
        progress: show a tqdm bar of finished episodes.
        desc: label of the progress bar.
    """
    _check_horizons(policy)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if max_concurrent is not None and max_concurrent < 1:
        raise ValueError(f"max_concurrent must be >= 1 or None, got {max_concurrent}")
    if pool is None:
        with EnvPool(workers) as own_pool:
            return run_episodes(
                policy,
                episodes,
                pool=own_pool,
                max_concurrent=max_concurrent,
                max_steps=max_steps,
                progress=progress,
                desc=desc,
            )
    from tqdm.auto import tqdm

    results: list[EpisodeResult | None] = [None] * len(episodes)
    size = max_concurrent or max(len(episodes), 1)
    with tqdm(total=len(episodes), desc=desc, unit="ep", disable=not progress, dynamic_ncols=True) as bar:
        for start in range(0, len(episodes), size):
            wave = episodes[start : start + size]

            def on_done(
                i: int, ok: bool, n_steps: int, wave: Sequence[Episode] = wave, start: int = start
            ) -> None:
                ep = wave[i]
                results[start + i] = EpisodeResult(ep.task, ep.env_task, ep.instruction, ep.seed, ok, n_steps)
                bar.update(1)

            _run_wave(policy, pool, wave, max_steps, on_done)
    return [r for r in results if r is not None]
