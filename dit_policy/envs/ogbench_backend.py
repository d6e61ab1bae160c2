"""The evaluation runner's env backend for OGBench `scene-v0` (`dit_policy.envs.backend`): single subtasks
and chains of subtasks in one persistent scene.

Env tasks: a subtask name (one goal, its prerequisites `ogbench_env.PREREQUISITES` set after the reset) or
"task<k>" (the chain of OGBench eval task k, from its initial scene `set_eval_task_scene`). A goal before a
chain's last counts once its check has held for `HOLD_STEPS` steps in a row (a drawer pushed to within
tolerance is still moving; switching instructions at the first step inside the tolerance let the next
subtask's motion drag it open again). The chain's last goal also needs OGBench's own goal rule
(`eval_task_goal_reached`). Every env task runs in the same scene env, so workers reuse envs across them
(`env_kind`, `retarget`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dit_policy.envs import ogbench_env as og

HOLD_STEPS = 10  # chain goals but the last must hold this many env steps in a row before the next instruction


def chain_env_task(task_id: int) -> str:
    """Backend env task of OGBench eval task `task_id`'s chain: "task<k>"."""
    return f"task{int(task_id)}"


def goals(env_task: str) -> tuple[list[str], int | None]:
    """(subtask chain, OGBench task id or None) of a backend env task."""
    if env_task in og.SUBTASKS:
        return [env_task], None
    if env_task.startswith("task") and env_task[4:].isdigit() and int(env_task[4:]) in og.EVAL_TASKS:
        task_id = int(env_task[4:])
        chain = og.eval_task_subtasks(task_id)
        if chain is None:
            raise ValueError(f"OGBench task {task_id} has no subtask chain")
        return chain, task_id
    raise ValueError(
        f"unknown OGBench env task '{env_task}', expected a subtask of {list(og.SUBTASKS)} or task1..task5"
    )


class SceneSlot:
    """One OGBench scene env and the goal its episode is at."""

    def __init__(self, env_task: str) -> None:
        self.env = og.make_env()
        self.aim(env_task)

    def aim(self, env_task: str) -> None:
        """Give the slot the goals of `env_task` (a subtask or a chain); the next reset starts it."""
        self.goals, self.task_id = goals(env_task)
        self.stage = 0
        self.held = 0  # consecutive steps the current goal's check has held


class SceneBackend:
    """The OGBench scene backend (see the module doc). Stateless, so it pickles into env workers."""

    def make_env(self, task: str) -> SceneSlot:
        return SceneSlot(task)

    def env_kind(self, task: str) -> str:
        """Every subtask and chain runs in the same scene env, so a worker reuses idle envs across them: it
        holds as many envs as episodes in flight (each ~165 MB), not one per episode of the evaluation."""
        return "scene"

    def retarget(self, slot: SceneSlot, task: str) -> None:
        slot.aim(task)

    def reset(self, slot: SceneSlot, seed: int) -> np.ndarray:
        og.reset(slot.env, seed)
        slot.stage = slot.held = 0
        if slot.task_id is None:
            state, _ = og.set_scene(slot.env, **og.PREREQUISITES[slot.goals[0]])
        else:
            state, _ = og.set_eval_task_scene(slot.env, slot.task_id)
        return state

    def step(self, slot: SceneSlot, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Success: the current goal's subtask check (the last goal of a chain also needs OGBench's rule);
        on a success the slot moves on to its next goal."""
        state, _ = og.step(slot.env, np.asarray(action, np.float32))
        if slot.stage >= len(slot.goals):
            return state, False
        ok = og.subtask_success(slot.env, slot.goals[slot.stage])
        if slot.task_id is not None:
            if slot.stage == len(slot.goals) - 1:
                ok = ok and og.eval_task_goal_reached(slot.env, slot.task_id)
            else:
                slot.held = slot.held + 1 if ok else 0
                ok = slot.held >= HOLD_STEPS
        if ok:
            slot.stage += 1
            slot.held = 0
        return state, ok

    def make_renderer(self, slot: SceneSlot, cameras: list[str], size: int) -> Any:
        """The scene's cameras (`ogbench_env.CAMERAS`), rendered after the reset's scene changes and every step."""
        return og.make_renderer(slot.env, cameras, size)
