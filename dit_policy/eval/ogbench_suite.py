"""Language-conditioned evaluation on OGBench `scene-v0` (suite "ogbench-scene"): single subtasks and chains.

Two evaluations share one pool of OGBench env workers (runner backend "ogbench"):
  subtasks  per subtask, `episodes_per_task` scenes from eval reset seeds (`ogbench_env.episode_seed("eval",
            ...)`, disjoint from every training demo) with the subtask's prerequisites set (`PREREQUISITES`),
            a train paraphrase (round-robin); success = the subtask's check within `max_steps` env steps ->
            per-subtask success, Wilson 95% CI (and the same episodes with held-out paraphrases)
  chains    OGBench's five evaluation tasks: the task's initial scene (`set_eval_task_scene`), then the
            instructions of `eval_task_subtasks(task_id)` (train paraphrases) one after the other; each
            subtask gets `max_steps` steps, the chain stops at the first failure (CALVIN-style). A goal
            before the last counts once its check has held for `HOLD_STEPS` steps in a row (a drawer
            pushed to within tolerance is still moving; switching instructions at the first step inside
            the tolerance let the next subtask's motion drag it open again). The chain's last goal also
            needs OGBench's own goal rule (`eval_task_goal_reached`). Reported per task:
            subtasks completed in a row, their mean ("avg_len"), and task success.

Image policies: the policy's cameras for the UR5e (`policy.cameras` with the UR5e selected; some of
`ogbench_env.CAMERAS`) are rendered by the workers after every reset and step (`ogbench_env.make_renderer`).

Env tasks of the backend: a subtask name (one goal, its prerequisites set after the reset) or "task<k>"
(the chain of OGBench eval task k). `OGBenchOraclePolicy` drives ogbench_env's Markov oracles from the
40-d state alone (a private shadow env rebuilds the scene from it), the suite's upper bound.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import ogbench_env as og
from dit_policy.envs import ogbench_oracle as oracle_mod
from dit_policy.eval import chains as calvin_protocol
from dit_policy.eval.runner import use_embodiment

SUITE = "ogbench-scene"
EMBODIMENT_NAME: str = og.EMBODIMENT["name"]  # "ur5e_ogbench_scene"
DEFAULT_MAX_STEPS = 200  # per subtask; the oracles need ~40-110
# Episodes in flight when the caller sets no max_concurrent: each scene env holds ~165 MB in its worker (the
# first ~580 MB), so all 240 episodes of 20 per subtask at once were killed for memory on a 24 GiB machine.
# Waves change no result: every episode draws its own noise (runner.noise_seed).
DEFAULT_MAX_CONCURRENT = 48
CHAIN_TASK_IDS: tuple[int, ...] = tuple(sorted(og.EVAL_TASKS))
_CHAIN_SEED_OFFSET = 5_000_000  # chain episodes draw eval seeds far from the subtask episodes

PREREQUISITES = og.PREREQUISITES
HOLD_STEPS = 10  # chain goals but the last must hold this many env steps in a row before the next instruction


def chain_env_task(task_id: int) -> str:
    """Backend env task of OGBench eval task `task_id`'s chain: "task<k>"."""
    return f"task{int(task_id)}"


def _goals(env_task: str) -> tuple[list[str], int | None]:
    """(subtask chain, OGBench task id or None) of a backend env task."""
    calvin = calvin_protocol.parse_env_task(env_task)
    if calvin is not None:
        return calvin, None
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


class _SceneSlot:
    """One OGBench scene env and the goal its episode is at."""

    def __init__(self, env_task: str) -> None:
        self.env = og.make_env()
        self.aim(env_task)

    def aim(self, env_task: str) -> None:
        """Give the slot the goals of `env_task` (a subtask or a chain); the next reset starts it."""
        self.goals, self.task_id = _goals(env_task)
        # a CALVIN-protocol chain starts from the reset's own scene
        self.from_reset = env_task.startswith(calvin_protocol.ENV_TASK_PREFIX)
        self.stage = 0
        self.held = 0  # consecutive steps the current goal's check has held


class _Backend:
    """The runner's "ogbench" env backend (see runner's module doc)."""

    @staticmethod
    def make_env(task: str) -> _SceneSlot:
        return _SceneSlot(task)

    @staticmethod
    def env_kind(task: str) -> str:
        """Every subtask and chain runs in the same scene env, so a worker reuses idle envs across them: it
        holds as many envs as episodes in flight (each ~165 MB), not one per episode of the evaluation."""
        return "scene"

    @staticmethod
    def retarget(slot: _SceneSlot, task: str) -> None:
        slot.aim(task)

    @staticmethod
    def reset(slot: _SceneSlot, seed: int) -> np.ndarray:
        state, _ = og.reset(slot.env, seed)
        slot.stage = slot.held = 0
        if slot.task_id is not None:
            state, _ = og.set_eval_task_scene(slot.env, slot.task_id)
        elif not slot.from_reset:
            state, _ = og.set_scene(slot.env, **PREREQUISITES[slot.goals[0]])
        return state

    @staticmethod
    def step(slot: _SceneSlot, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Success: the current goal's subtask check (the last goal of a chain also needs OGBench's rule);
        on a success the slot moves on to its next goal."""
        state, _ = og.step(slot.env, np.asarray(action, np.float32))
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

    @staticmethod
    def make_renderer(slot: _SceneSlot, cameras: list[str], size: int) -> Any:
        """The scene's cameras (`ogbench_env.CAMERAS`), rendered after the reset's scene changes and every step."""
        return og.make_renderer(slot.env, cameras, size)


BACKEND = _Backend()


# --- the oracle policy ----------------------------------------------------------------------------------

_XYZ_CENTER = np.array([0.425, 0.0, 0.0])


def instruction_to_subtask() -> dict[str, str]:
    """Every paraphrase (train and held-out) -> its subtask."""
    return {
        text: t for t in og.SUBTASKS for split in ("train", "heldout") for text in og.instructions(t, split)
    }


class OGBenchOraclePolicy:
    """OGBench's Markov oracles behind the `predict_action_chunk` interface (To = H = Ta = 1).

    Maps each instruction to its subtask and computes the oracle's action from the latest 40-d state: a
    private scene env is set to the state's arm, cube, buttons, drawer and window, the oracle targets are
    pointed at the subtask (`set_subtask_target`), and the proprioceptive info is taken from the state.
    Serves only the embodiment "ur5e_ogbench_scene".
    """

    obs_horizon: int = 1
    action_horizon: int = 1
    action_exec: int = 1

    def __init__(self) -> None:
        self.embodiment_names = [EMBODIMENT_NAME]
        self.active = EMBODIMENT_NAME
        self.action_dim = int(og.EMBODIMENT["action_dim"])
        self._subtask_of = instruction_to_subtask()
        self._env: Any = None
        self._oracles: dict[str, Any] = {}

    def select_embodiment(self, name: str) -> None:
        if name not in self.embodiment_names:
            raise ValueError(f"unknown embodiment '{name}', this policy serves {self.embodiment_names}")
        self.active = name

    def subtask_of(self, instruction: str) -> str:
        try:
            return self._subtask_of[instruction]
        except KeyError:
            raise ValueError(f"OGBenchOraclePolicy does not know the instruction '{instruction}'") from None

    def _action(self, state: np.ndarray, subtask: str) -> np.ndarray:
        if self._env is None:
            self._env = og.make_env()
            og.reset(self._env, 0)
            self._oracles = oracle_mod.make_oracles(self._env, "markov")
        env, u = self._env, self._env.unwrapped
        s = state.astype(np.float64)  # layout: ogbench_env.STATE_NAMES
        u._data.qpos[u._arm_joint_ids] = s[0:6]
        u._data.qvel[u._arm_joint_ids] = s[6:12]
        u._data.joint("object_joint_0").qpos[3:7] = s[22:26]
        og.set_scene(
            env,
            cube_xyz=s[19:22] / 10.0 + _XYZ_CENTER,
            button_states=(int(s[29] > 0.5), int(s[33] > 0.5)),
            drawer_pos=s[36] / 18.0,
            window_pos=s[38] / 15.0,
        )
        # a fixed rng per subtask: the same cube target (yaw, jitter) at every step
        info = og.set_subtask_target(env, subtask, np.random.default_rng(og.SUBTASKS.index(subtask)))
        info["proprio/effector_pos"] = s[12:15] / 10.0 + _XYZ_CENTER
        info["proprio/effector_yaw"] = np.array([np.arctan2(s[16], s[15])])
        info["proprio/gripper_opening"] = np.array([s[17] / 3.0])
        info["proprio/gripper_contact"] = np.array([s[18]])
        oracle = self._oracles[og.ORACLE_FAMILY[subtask]]
        with oracle_mod.seeded_global_rng(0):
            oracle.reset(s, info)
        return np.clip(np.asarray(oracle.select_action(s, info), np.float64), -1.0, 1.0)

    def predict_action_chunk(
        self, obs: dict[str, Any], instruction: list[str], embodiment: str | None = None
    ):
        """obs["state"] [B, To, 40] -> actions [B, 1, 5] from each instruction's oracle on the last state."""
        import torch

        name = embodiment or self.active
        if name not in self.embodiment_names:
            raise ValueError(f"unknown embodiment '{name}', this policy serves {self.embodiment_names}")
        state = obs["state"]
        if state.ndim != 3 or state.shape[0] != len(instruction):
            raise ValueError(
                f"obs['state'] must be [B, To, S] with B = len(instruction) = {len(instruction)}, "
                f"got {tuple(state.shape)}"
            )
        last = state[:, -1].detach().cpu().numpy()  # (B, 40)
        actions = np.zeros((len(instruction), self.action_dim), np.float32)  # (B, 5)
        for b, text in enumerate(instruction):
            actions[b] = self._action(last[b], self.subtask_of(text))
        return torch.from_numpy(actions)[:, None]  # (B, 1, 5)


# --- the suite ------------------------------------------------------------------------------------------


def resolve_subtasks(tasks: Sequence[str] | None = None) -> tuple[str, ...]:
    """All subtasks, or the given subset (in the given order). ValueError names a bad value."""
    if tasks is None:
        return og.SUBTASKS
    tasks = tuple(tasks)
    unknown = [t for t in tasks if t not in og.SUBTASKS]
    if unknown:
        raise ValueError(
            f"unknown task(s) {unknown} for suite '{SUITE}', expected some of {list(og.SUBTASKS)}"
        )
    if not tasks or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be a non-empty list without repeats, got {list(tasks)}")
    return tasks


def build_subtask_episodes(subtasks: Sequence[str], episodes_per_task: int, seed: int, split: str = "train"):
    """Single-subtask episodes: eval seeds per subtask, paraphrases of `split` round-robin."""
    from dit_policy.eval.runner import Episode

    episodes = []
    for t in subtasks:
        texts = og.instructions(t, split)
        k = og.SUBTASKS.index(t)
        for i in range(episodes_per_task):
            episodes.append(Episode(t, og.episode_seed("eval", seed, k * 10_000 + i), texts[i % len(texts)]))
    return episodes


def build_chain_episodes(task_ids: Sequence[int], episodes_per_task: int, seed: int):
    """Chain episodes of OGBench eval tasks: eval seeds, train paraphrase i (round-robin) of every subtask."""
    from dit_policy.eval.runner import Episode

    episodes = []
    for task_id in task_ids:
        for i in range(episodes_per_task):
            texts = og.eval_task_instructions(task_id, "train", i)
            if texts is None:
                continue
            s = og.episode_seed("eval", seed, _CHAIN_SEED_OFFSET + task_id * 10_000 + i)
            name = chain_env_task(task_id)
            episodes.append(Episode(name, s, texts[0], name, tuple(texts[1:])))
    return episodes


def evaluate_ogbench(
    policy: Any,
    episodes_per_task: int = 10,
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    workers: int = 2,
    heldout: bool = True,
    chains: bool = True,
    tasks: Sequence[str] | None = None,
    chain_tasks: Sequence[int] | None = None,
    progress: bool = True,
    checkpoint: str | None = None,
    max_concurrent: int | None = None,
    max_steps: int | None = None,
    calvin_chains: int = 0,
    calvin_max_steps: int | None = None,
) -> dict[str, Any]:
    """Run the ogbench-scene suite (see the module doc); return (and optionally write) the report.

    With `calvin_chains` > 0 it also runs that many CALVIN-protocol chains (`dit_policy.eval.chains`, its
    per-subtask step limit `calvin_max_steps`, default CALVIN's 12 s = 240 steps) into report["calvin"]
    (else None); their per-chain results go to out_dir/calvin_chains.jsonl, from which a rerun resumes.

    Returns the MetaWorld report format (`suites.evaluate`) with "suite": "ogbench-scene", the subtasks
    as "tasks", "instruction_swap": None, and "chains": {"episodes_per_task", "avg_len", "success",
    "per_task": {"task<k>": {"subtasks", "completed": [per episode], "avg_len", "success"}}} | None.
    """
    from dit_policy.eval.report import write_report
    from dit_policy.eval.runner import EnvPool, run_episodes
    from dit_policy.eval.suites import _check_counts, _mean, base_report

    subtasks = resolve_subtasks(tasks)
    _check_counts(episodes_per_task, seed)
    max_steps = DEFAULT_MAX_STEPS if max_steps is None else int(max_steps)
    task_ids = tuple(CHAIN_TASK_IDS if chain_tasks is None else chain_tasks)
    bad = [t for t in task_ids if t not in og.EVAL_TASKS]
    if bad:
        raise ValueError(f"unknown OGBench eval task id(s) {bad}, expected some of {list(CHAIN_TASK_IDS)}")
    with use_embodiment(policy, EMBODIMENT_NAME):  # a multi-robot policy: the UR5e's cameras
        unknown = [c for c in getattr(policy, "cameras", None) or [] if c not in og.CAMERAS]
    if unknown:
        raise ValueError(f"the policy's UR5e camera(s) {unknown} are not OGBench scene cameras {list(og.CAMERAS)}")
    if calvin_chains < 0:
        raise ValueError(f"calvin_chains must be >= 0, got {calvin_chains}")
    kinds = ["main"] + (["heldout"] if heldout else []) + (["chains"] if chains and task_ids else [])
    kinds += ["calvin"] if calvin_chains else []
    calvin = None
    t_start = time.perf_counter()
    wall: dict[str, float] = {}
    runs: dict[str, list] = {}
    with use_embodiment(policy, EMBODIMENT_NAME), EnvPool(workers, backend="ogbench") as pool:
        for kind in kinds:
            t0 = time.perf_counter()
            if kind == "calvin":
                calvin = calvin_protocol.run_chains(
                    policy, pool, calvin_chains, seed, out_dir, calvin_max_steps,
                    max_concurrent or DEFAULT_MAX_CONCURRENT, progress, checkpoint,
                )
                wall[kind] = time.perf_counter() - t0
                continue
            if kind == "chains":
                episodes = build_chain_episodes(task_ids, episodes_per_task, seed)
            else:
                split = "heldout" if kind == "heldout" else "train"
                episodes = build_subtask_episodes(subtasks, episodes_per_task, seed, split)
            runs[kind] = run_episodes(
                policy,
                episodes,
                pool=pool,
                max_concurrent=max_concurrent or DEFAULT_MAX_CONCURRENT,
                max_steps=max_steps,
                progress=progress,
                desc=f"{SUITE} {kind}",
            )
            wall[kind] = time.perf_counter() - t0
    wall["total"] = time.perf_counter() - t_start

    report = base_report(SUITE, subtasks, runs, episodes_per_task, checkpoint, seed, max_steps)
    report["embodiment"] = EMBODIMENT_NAME
    report["chains"] = None
    if "chains" in runs:
        per_task: dict[str, Any] = {}
        for task_id in task_ids:
            name = chain_env_task(task_id)
            rs = [r for r in runs["chains"] if r.env_task == name]
            per_task[name] = {
                "subtasks": og.eval_task_subtasks(task_id),
                "completed": [r.completed for r in rs],
                "avg_len": _mean([r.completed for r in rs]),
                "success": _mean([r.success for r in rs]),
            }
        report["chains"] = {
            "episodes_per_task": episodes_per_task,
            "avg_len": _mean([r.completed for r in runs["chains"]]),
            "success": _mean([r.success for r in runs["chains"]]),
            "per_task": per_task,
        }
    report["calvin"] = calvin
    report["wall_s"] = wall
    report["videos"] = {}
    report["episodes"] = [
        {
            "eval": kind,
            **{
                f: getattr(r, f)
                for f in ("task", "env_task", "instruction", "seed", "success", "steps", "completed")
            },
        }
        for kind, results in runs.items()
        for r in results
    ]
    if out_dir is not None:
        write_report(report, out_dir)
    return report
