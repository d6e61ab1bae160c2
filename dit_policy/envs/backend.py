"""What the evaluation runner's env workers need from a simulator: the `EnvBackend` protocol.

A backend object is made in the main process (by a suite's `make_backend()`) and pickled into every env
worker process (spawned or forkserver), so it must be a picklable instance of a module-level class that
holds no env: the workers build their envs with it. Each backend lives beside its env module
(`metaworld_env.MetaWorldBackend`, `ogbench_backend.SceneBackend`).

Required:
    make_env(task) -> env                 build an env for env task `task` (slow; the workers pool envs)
    reset(env, seed) -> state float32 [S] reset to the scene of `seed` (a reset seed or an init-state index)
    step(env, action [A]) -> (state float32 [S], success bool)   success: the episode's current goal reached
    make_renderer(env, cameras, size) -> object with render() -> {camera: uint8 [size, size, 3]} (upright)
                                          and close()
Optional:
    env_kind(task) -> str       envs of equal kind are reused across tasks (default: every task its own kind)
    retarget(env, task)         re-aim a reused env at `task` before its reset (with env_kind)
Chains: a backend whose env task defines several goals advances to the next goal on each success; the runner
gives the next instruction on the same successes.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class EnvBackend(Protocol):
    """See the module doc."""

    def make_env(self, task: str) -> Any: ...

    def reset(self, env: Any, seed: int) -> np.ndarray: ...

    def step(self, env: Any, action: np.ndarray) -> tuple[np.ndarray, bool]: ...

    def make_renderer(self, env: Any, cameras: list[str], size: int) -> Any: ...
