"""The evaluation runner's env backend for OGBench `scene-v0` (`dit_policy.envs.backend`): single subtasks
and chains of subtasks in one persistent scene.

Env tasks: a subtask name (one goal, its prerequisites `ogbench_env.PREREQUISITES` set after the reset),
"<told>@<layout>" (the instruction-swap check, `swap_env_task`: subtask `layout`'s prerequisites set, the
goal subtask `told`), "task<k>" (the chain of OGBench eval task k, from its initial scene `set_eval_task_scene`), or
"calvin:<subtask>,<subtask>,..." (a CALVIN-protocol chain, `dit_policy.eval.chains`: those goals in turn
from the reset's own random scene, `reset_chain_env_task`). A goal before a
chain's last counts once its check has held for `HOLD_STEPS` steps in a row (a drawer pushed to within
tolerance is still moving; switching instructions at the first step inside the tolerance let the next
subtask's motion drag it open again). The chain's last goal also needs OGBench's own goal rule
(`eval_task_goal_reached`). Every env task runs in the same scene env, so workers reuse envs across them
(`env_kind`, `retarget`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import ogbench_env as og

HOLD_STEPS = 10  # chain goals but the last must hold this many env steps in a row before the next instruction


def chain_env_task(task_id: int) -> str:
    """Backend env task of OGBench eval task `task_id`'s chain: "task<k>"."""
    return f"task{int(task_id)}"


RESET_CHAIN_PREFIX = "calvin:"


def reset_chain_env_task(subtasks: Sequence[str]) -> str:
    """Env task of a chain of `subtasks` from the reset's own scene (no prerequisites set): "calvin:a,b,..."."""
    return RESET_CHAIN_PREFIX + ",".join(subtasks)


def swap_env_task(told: str, layout: str) -> str:
    """Env task of the instruction-swap check: the scene of subtask `layout` (its prerequisites set after the
    reset), the goal subtask `told`: "<told>@<layout>"."""
    return f"{told}@{layout}"


def parse_swap(env_task: str) -> tuple[str, str] | None:
    """(told, layout) of a `swap_env_task`, None for another env task; ValueError if malformed."""
    if "@" not in env_task:
        return None
    told, layout = env_task.split("@", 1)
    bad = [t for t in (told, layout) if t not in og.SUBTASKS]
    if bad:
        raise ValueError(f"swap env task '{env_task}' has unknown subtask(s) {bad}, expected some of "
                         f"{list(og.SUBTASKS)}")
    return told, layout


def scene_subtask(env_task: str) -> str | None:
    """The subtask whose prerequisites the reset sets for a single-goal env task (a swap's layout subtask),
    None for a chain."""
    swap = parse_swap(env_task)
    if swap is not None:
        return swap[1]
    return env_task if env_task in og.SUBTASKS else None


def parse_reset_chain(env_task: str) -> list[str] | None:
    """The subtasks of a `reset_chain_env_task`, None for another env task; ValueError if malformed."""
    if not env_task.startswith(RESET_CHAIN_PREFIX):
        return None
    subtasks = env_task.removeprefix(RESET_CHAIN_PREFIX).split(",")
    bad = [t for t in subtasks if t not in og.SUBTASKS]
    if bad:
        raise ValueError(
            f"chain env task '{env_task}' has unknown subtask(s) {bad}, expected some of {list(og.SUBTASKS)}"
        )
    return subtasks


def goals(env_task: str) -> tuple[list[str], int | None]:
    """(subtask chain, OGBench task id or None) of a backend env task."""
    chain = parse_reset_chain(env_task)
    if chain is not None:
        return chain, None
    if env_task in og.SUBTASKS:
        return [env_task], None
    swap = parse_swap(env_task)
    if swap is not None:
        return [swap[0]], None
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
        self.scene = scene_subtask(env_task)  # whose prerequisites the reset sets (None for a chain)
        self.from_reset = env_task.startswith(RESET_CHAIN_PREFIX)  # the reset's own scene, no prerequisites
        self.stage = 0
        self.held = 0  # consecutive steps the current goal's check has held


class SceneBackend:
    """The OGBench scene backend (see the module doc). Stateless, so it pickles into env workers.

    `layout` (`ogbench_env.STATE_LAYOUTS`) is the state layout it returns: "scene" (40-d), "relative" (51-d) or
    "proprio" (19-d: the arm and gripper only, for camera policies).
    """

    def __init__(self, layout: str = "scene") -> None:
        og.embodiment(layout)  # validates it
        self.layout = layout

    def make_env(self, task: str) -> SceneSlot:
        return SceneSlot(task)

    def env_kind(self, task: str) -> str:
        """Every subtask and chain runs in the same scene env, so a worker reuses idle envs across them: it
        holds as many envs as episodes in flight (each ~165 MB), not one per episode of the evaluation."""
        return "scene"

    def retarget(self, slot: SceneSlot, task: str) -> None:
        slot.aim(task)

    def reset(self, slot: SceneSlot, seed: int) -> np.ndarray:
        state, _ = og.reset(slot.env, seed)
        slot.stage = slot.held = 0
        if slot.task_id is not None:
            state, _ = og.set_eval_task_scene(slot.env, slot.task_id)
        elif not slot.from_reset:
            state, _ = og.set_scene(slot.env, **og.PREREQUISITES[slot.scene])
        return og.layout_state(self.layout, state)

    def step(self, slot: SceneSlot, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Success: the current goal's subtask check (the last goal of a chain also needs OGBench's rule);
        on a success the slot moves on to its next goal."""
        state, _ = og.step(slot.env, np.asarray(action, np.float32))
        state = og.layout_state(self.layout, state)
        if slot.stage >= len(slot.goals):
            return state, False
        ok = og.subtask_success(slot.env, slot.goals[slot.stage])
        if slot.stage < len(slot.goals) - 1:
            slot.held = slot.held + 1 if ok else 0
            ok = slot.held >= HOLD_STEPS
        elif slot.task_id is not None:
            ok = ok and og.eval_task_goal_reached(slot.env, slot.task_id)
        if ok:
            slot.stage += 1
            slot.held = 0
        return state, ok

    def make_renderer(self, slot: SceneSlot, cameras: list[str], size: int) -> Any:
        """The scene's cameras (`ogbench_env.CAMERAS`), rendered after the reset's scene changes and every step."""
        return og.make_renderer(slot.env, cameras, size)
