"""OGBench's scripted oracles on our scene subtasks (demo generation, and the oracle checks of the tests).

make_oracles(env, kind)   OGBench's oracles, one per object family: 'plan' (its `play` datasets; keyframe
                          plans with correlated noise, yaw fixed to wrap angles) or 'markov' (its `noisy` ones).
seeded_global_rng(seed)   the oracles draw from NumPy's global RNG: seed it per episode, restore it after.
run_subtask(...)          one subtask driven by its oracle until done -> SubtaskRollout (states, actions, frames).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from dit_policy.envs.ogbench_env import ORACLE_FAMILY, is_healthy, set_subtask_target, step, subtask_success

MAX_SUBTASK_STEPS = 300  # the plan oracles finish in ~40-110 steps; this only guards against a stuck one

ORACLE_KINDS = ("plan", "markov")
# Seconds per keyframe segment of the drawer/window plan oracles. OGBench's default 0.4 s gives the arm too
# little time to reach a far handle and descend onto it: open_drawer from random arm poses (60 tries)
# succeeds 68% with 0.4 s, 87% with 0.5 s, 92% with 0.6 s, 95% with 0.7 s.
PLAN_SLIDE_SEGMENT_DT = 0.7


def _wrap_angle(x: float) -> float:
    return float((x + np.pi) % (2 * np.pi) - np.pi)


def _yaw_wrapped(plan_cls: type) -> type:
    """`plan_cls` with its yaw action computed from the wrapped angle difference.

    OGBench's `PlanOracle.select_action` subtracts the effector yaw from the planned yaw without wrapping,
    so when the plan's yaw crosses +-pi (e.g. a drawer handle at yaw pi) the action turns the gripper the
    long way round and it can reach the handle misaligned.
    """

    class YawWrapped(plan_cls):
        def select_action(self, ob, info):
            action = np.array(super().select_action(ob, info), dtype=np.float64)
            idx = min(int((info["time"][0] - self._t_init + 1e-7) // self._env_dt), len(self._plan) - 1)
            raw = np.zeros(5)
            raw[3] = _wrap_angle(self._plan[idx][3] - info["proprio/effector_yaw"][0])
            action[3] = self._env.unwrapped.normalize_action(raw)[3]
            return action

    YawWrapped.__name__ = YawWrapped.__qualname__ = f"{plan_cls.__name__}YawWrapped"
    return YawWrapped


def make_oracles(env, kind: str = "plan", noise: float = 0.1) -> dict:
    """OGBench's scripted oracles, one per family, as its own data collection builds them.

    'plan' (OGBench's `play` datasets): non-Markovian, follows an interpolated keyframe plan with temporally
    correlated noise (`noise`); its yaw action is fixed to wrap angles (`_yaw_wrapped`). 'markov'
    (OGBench's `noisy` datasets): closed-loop, saturated actions; no noise is added here.
    """
    if kind == "plan":
        from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
        from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
        from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
        from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

        kw = {"env": env, "noise": noise, "noise_smoothing": 0.5}
        return {
            "cube": _yaw_wrapped(CubePlanOracle)(**kw),
            "button": _yaw_wrapped(ButtonPlanOracle)(**kw),
            "drawer": _yaw_wrapped(DrawerPlanOracle)(segment_dt=PLAN_SLIDE_SEGMENT_DT, **kw),
            "window": _yaw_wrapped(WindowPlanOracle)(segment_dt=PLAN_SLIDE_SEGMENT_DT, **kw),
        }
    if kind == "markov":
        from ogbench.manipspace.oracles.markov.button_markov import ButtonMarkovOracle
        from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
        from ogbench.manipspace.oracles.markov.drawer_markov import DrawerMarkovOracle
        from ogbench.manipspace.oracles.markov.window_markov import WindowMarkovOracle

        return {
            "cube": CubeMarkovOracle(env=env, min_norm=0.4, max_step=100),
            "button": ButtonMarkovOracle(env=env, min_norm=0.4),
            "drawer": DrawerMarkovOracle(env=env, min_norm=0.4),
            "window": WindowMarkovOracle(env=env, min_norm=0.4),
        }
    raise ValueError(f"oracle kind must be one of {list(ORACLE_KINDS)}, got '{kind}'")


@contextlib.contextmanager
def seeded_global_rng(seed: int) -> Iterator[None]:
    """Seed NumPy's global RNG (which OGBench's oracles draw from) and restore the caller's state after."""
    saved = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(saved)


@dataclass
class SubtaskRollout:
    """One subtask driven by its oracle: states observed before each action, and the actions executed."""

    subtask: str
    states: np.ndarray  # [T, 40] float32
    actions: np.ndarray  # [T, 5] float32, the oracle's (without any executed noise)
    success: bool
    healthy: bool
    frames: dict[str, np.ndarray] | None = None  # camera -> uint8 [T, h, w, 3], frame t shows state t


def run_subtask(
    env,
    oracles: dict,
    subtask: str,
    state: np.ndarray,
    rng: np.random.Generator,
    max_steps: int = MAX_SUBTASK_STEPS,
    renderer=None,
    action_noise: float = 0.0,
) -> tuple[SubtaskRollout, np.ndarray]:
    """Drive `subtask` with its oracle until the oracle is done (it retracts the arm to a random pose).

    Call inside `seeded_global_rng` for reproducibility. Success is judged once the oracle is done, from
    the scene state; the subtask also fails if the cube leaves the table/drawer (`is_healthy`) or the oracle
    is not done after `max_steps`. With a `renderer` (`make_renderer`), its cameras are rendered before
    every action (rendering draws no random numbers). With `action_noise` s > 0 (DART-style), the env executes
    the oracle's action plus Gaussian noise of std s (from `rng`, clipped to [-1, 1]) while the rollout records
    the oracle's own action: the demos then show how the oracle corrects the deviations it is pushed into.
    Returns the rollout and the state after its last action.
    """
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    info = set_subtask_target(env, subtask, rng)
    oracle = oracles[ORACLE_FAMILY[subtask]]
    oracle.reset(state, info)
    states, actions = [], []
    images: dict[str, list[np.ndarray]] = {c: [] for c in (renderer.cameras if renderer else ())}
    healthy = True
    for _ in range(max_steps):
        action = np.clip(np.asarray(oracle.select_action(state, info)), -1.0, 1.0).astype(np.float32)
        states.append(state)
        actions.append(action)
        if renderer is not None:
            for cam, image in renderer.render().items():
                images[cam].append(image)
        executed = action
        if action_noise > 0:
            executed = np.clip(action + rng.normal(0.0, action_noise, action.shape), -1.0, 1.0).astype(np.float32)
        state, info = step(env, executed)
        healthy = healthy and is_healthy(env)
        if oracle.done or not healthy:
            break
    success = healthy and oracle.done and subtask_success(env, subtask)
    frames = {c: np.stack(v) for c, v in images.items()} if renderer is not None else None
    rollout = SubtaskRollout(subtask, np.stack(states), np.stack(actions), success, healthy, frames)
    return rollout, state
