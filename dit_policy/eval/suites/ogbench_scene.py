"""Suite "ogbench-scene": language-conditioned evaluation on OGBench `scene-v0`, single subtasks and chains.

Two evaluations share one pool of OGBench env workers (`dit_policy.envs.ogbench_backend.SceneBackend`):
  subtasks  per subtask, `episodes_per_task` scenes from eval reset seeds (`ogbench_env.episode_seed("eval",
            ...)`, disjoint from every training demo) with the subtask's prerequisites set (`PREREQUISITES`),
            a train paraphrase (round-robin); success = the subtask's check within `max_steps` env steps ->
            per-subtask success, Wilson 95% CI (and the same episodes with held-out paraphrases)
  swap      the instruction-swap check in the shared scene: subtask A's scenes (its prerequisites set, the same
            eval seeds), the instruction of another subtask B feasible there (`SWAP_TOLD[A]`, train
            paraphrases) -> "followed": B's check within `max_steps` (env task "B@A"); and the same episodes
            again with A's check ("still_does_scene_task": the task the layout usually goes with)
  chains    OGBench's five evaluation tasks: the task's initial scene (`set_eval_task_scene`), then the
            instructions of `eval_task_subtasks(task_id)` (train paraphrases) one after the other; each
            subtask gets `max_steps` steps, the chain stops at the first failure (CALVIN-style; the backend's
            `HOLD_STEPS` rule for goals before the last, OGBench's own goal rule for the last). Reported per
            task: subtasks completed in a row, their mean ("avg_len"), and task success.
  calvin    with `calvin_chains` > 0: CALVIN-protocol chains (`dit_policy.eval.chains`: 5 subtasks drawn
            from each reset's symbolic state, 240 steps each) -> report["calvin"] (avg_len with CI, success
            at 1..5, per subtask); per-chain results in out_dir/calvin_chains.jsonl, a rerun resumes.

Image policies: the policy's cameras for the UR5e (`policy.cameras` with the UR5e selected; some of
`ogbench_env.CAMERAS`) are rendered by the workers after every reset and step (`ogbench_env.make_renderer`).
`OGBenchOraclePolicy` drives ogbench_env's Markov oracles from the 40-d state alone (a private shadow env
rebuilds the scene from it), the suite's upper bound.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import ogbench_env as og
from dit_policy.envs import ogbench_oracle as oracle_mod
from dit_policy.envs.ogbench_backend import HOLD_STEPS, SceneBackend, chain_env_task, swap_env_task
from dit_policy.eval.embodiment import use_embodiment
from dit_policy.eval.metrics import base_report, mean
from dit_policy.eval.report import write_report
from dit_policy.eval.runner import EnvPool, Episode, policy_views, run_episodes
from dit_policy.eval.suite import EvalOptions, Suite
from dit_policy.eval.video import video_name, write_video

NAME = "ogbench-scene"
EMBODIMENT_NAME: str = og.EMBODIMENT["name"]  # "ur5e_ogbench_scene"
DEFAULT_MAX_STEPS = 200  # per subtask; the oracles need ~40-110
# Episodes in flight when the caller sets no max_concurrent: each scene env holds ~165 MB in its worker (the
# first ~580 MB), so all 240 episodes of 20 per subtask at once were killed for memory on a 24 GiB machine.
# Waves change no result: every episode draws its own noise (runner.noise_seed).
DEFAULT_MAX_CONCURRENT = 48
CHAIN_TASK_IDS: tuple[int, ...] = tuple(sorted(og.EVAL_TASKS))
_CHAIN_SEED_OFFSET = 5_000_000  # chain episodes draw eval seeds far from the subtask episodes

PREREQUISITES = og.PREREQUISITES
# The instruction-swap check: subtask A's scene (PREREQUISITES[A]) -> the subtask B the policy is told instead.
# Each B is possible in A's scene and not yet done there (the oracle follows every pair:
# tests/eval/test_ogbench_swap.py); the drawer and window stay unlocked, so the lock tasks press a button.
SWAP_TOLD: dict[str, str] = {
    "open_drawer": "lock_drawer",
    "close_drawer": "put_cube_in_drawer",
    "open_window": "lock_window",
    "close_window": "lock_drawer",
    "unlock_drawer": "unlock_window",
    "unlock_window": "unlock_drawer",
    "lock_drawer": "lock_window",
    "lock_window": "lock_drawer",
    "put_cube_in_drawer": "move_cube_left",
    "move_cube_left": "move_cube_right",
    "move_cube_middle": "move_cube_left",
    "move_cube_right": "move_cube_middle",
}
__all__ = ["HOLD_STEPS", "SUITE", "OGBenchOraclePolicy", "OGBenchSceneSuite", "evaluate_ogbench"]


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
    Serves the state layouts that hold the whole scene ("ur5e_ogbench_scene", "..._relative": it reads the first
    40 dims), not "..._proprio", which lacks the cube, buttons, drawer and window.
    """

    obs_horizon: int = 1
    action_horizon: int = 1
    action_exec: int = 1

    def __init__(self) -> None:
        self.embodiment_names = [og.embodiment(layout)["name"] for layout in og.STATE_LAYOUTS if layout != "proprio"]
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
        last = state[:, -1, :40].detach().cpu().numpy()  # (B, 40)
        actions = np.zeros((len(instruction), self.action_dim), np.float32)  # (B, 5)
        for b, text in enumerate(instruction):
            actions[b] = self._action(last[b], self.subtask_of(text))
        return torch.from_numpy(actions)[:, None]  # (B, 1, 5)


# --- the suite ------------------------------------------------------------------------------------------


def build_subtask_episodes(subtasks: Sequence[str], episodes_per_task: int, seed: int, split: str = "train"):
    """Single-subtask episodes: eval seeds per subtask, paraphrases of `split` round-robin."""
    episodes = []
    for t in subtasks:
        texts = og.instructions(t, split)
        for i, s in enumerate(subtask_seeds("eval", t, episodes_per_task, seed)):
            episodes.append(Episode(t, s, texts[i % len(texts)]))
    return episodes


def build_swap_episodes(subtasks: Sequence[str], episodes_per_task: int, seed: int, check: str):
    """Instruction-swap episodes: subtask A's eval seeds and scene, `SWAP_TOLD[A]`'s train paraphrases
    (round-robin). `check` "told": success is the told subtask's check (task = B, env task "B@A"); "scene":
    A's own check (task = A, env task A)."""
    episodes = []
    for a in subtasks:
        b = SWAP_TOLD[a]
        texts = og.instructions(b, "train")
        for i, s in enumerate(subtask_seeds("eval", a, episodes_per_task, seed)):
            if check == "told":
                episodes.append(Episode(b, s, texts[i % len(texts)], swap_env_task(b, a)))
            else:
                episodes.append(Episode(a, s, texts[i % len(texts)], a))
    return episodes


def swap_report(subtasks: Sequence[str], told: Sequence[Any], scene: Sequence[Any]) -> dict[str, Any]:
    """The "instruction_swap" report section from the two swap runs (results in `build_swap_episodes` order)."""
    per_followed = {a: mean([r.success for r in told if r.env_task == swap_env_task(SWAP_TOLD[a], a)])
                    for a in subtasks}
    per_scene = {a: mean([r.success for r in scene if r.env_task == a]) for a in subtasks}
    return {
        "followed": mean([r.success for r in told]),
        "still_does_scene_task": mean([r.success for r in scene]),
        "told": {a: SWAP_TOLD[a] for a in subtasks},
        "followed_per_task": per_followed,
        "per_task": per_scene,
        "pairs": {f"{a}<-{SWAP_TOLD[a]}": per_scene[a] for a in subtasks},  # as MetaWorld's: still does A
    }


def subtask_seeds(split: str, subtask: str, episodes: int, seed: int) -> list[int]:
    """Reset seeds of the first `episodes` single-subtask episodes of `subtask` ("eval") or of the first
    `episodes` demo episodes ("train": the generator's episode index i, which chains several subtasks)."""
    if split == "train":
        return [og.episode_seed("train", seed, i) for i in range(episodes)]
    k = og.SUBTASKS.index(subtask)
    return [og.episode_seed("eval", seed, k * 10_000 + i) for i in range(episodes)]


def chain_seed(task_id: int, episode: int, seed: int) -> int:
    """Reset seed of chain episode `episode` of OGBench eval task `task_id` (far from the subtask ones)."""
    return og.episode_seed("eval", seed, _CHAIN_SEED_OFFSET + task_id * 10_000 + episode)


def build_chain_episodes(task_ids: Sequence[int], episodes_per_task: int, seed: int):
    """Chain episodes of OGBench eval tasks: eval seeds, train paraphrase i (round-robin) of every subtask."""
    episodes = []
    for task_id in task_ids:
        for i in range(episodes_per_task):
            texts = og.eval_task_instructions(task_id, "train", i)
            if texts is None:
                continue
            s = chain_seed(task_id, i, seed)
            name = chain_env_task(task_id)
            episodes.append(Episode(name, s, texts[0], name, tuple(texts[1:])))
    return episodes


VIDEO_CAMERA = "front"  # videos of state-only policies
DEFAULT_VIDEO_SIZE = 224


def _first_of_each(episodes: Sequence[Episode], n: int) -> list[bool]:
    """Record flags: the first `n` episodes of each scene task (subtask or chain task)."""
    seen: dict[str, int] = {}
    flags = []
    for e in episodes:
        key = e.env_task or e.task
        seen[key] = seen.get(key, 0) + 1
        flags.append(seen[key] <= n)
    return flags


class OGBenchSceneSuite(Suite):
    """The ogbench-scene suite (see the module doc)."""

    name = NAME
    embodiment = og.EMBODIMENT
    max_steps = DEFAULT_MAX_STEPS
    generator = "ogbench"
    generate_defaults = {"env": "scene"}
    default_max_concurrent = DEFAULT_MAX_CONCURRENT
    has_calvin_chains = True

    def tasks(self) -> tuple[str, ...]:
        return og.SUBTASKS

    def instructions(self, task: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return tuple(og.instructions(task, "train")), tuple(og.instructions(task, "heldout"))

    def eval_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        return subtask_seeds("eval", task, episodes, seed)

    def demo_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        return subtask_seeds("train", task, episodes, seed)

    def chain_seeds(self, task_id: int, episodes: int, seed: int = 0) -> list[int]:
        """Reset seeds of the first `episodes` chain episodes of OGBench eval task `task_id`."""
        return [chain_seed(task_id, i, seed) for i in range(episodes)]

    def make_backend(self, layout: str = "scene") -> SceneBackend:
        return SceneBackend(layout)

    def policy_embodiment(self, policy: Any) -> dict[str, Any]:
        """The spec of the first state layout (scene, relative, proprio) that `policy` serves, else the scene one."""
        return self.first_served(policy, [og.embodiment(layout) for layout in og.STATE_LAYOUTS])

    def expert(self) -> OGBenchOraclePolicy:
        return OGBenchOraclePolicy()

    def cameras(self) -> tuple[str, ...]:
        return og.CAMERAS

    def evaluate(self, policy: Any, options: EvalOptions, chain_tasks: Sequence[int] | None = None) -> dict[str, Any]:
        """Run the suite (see the module doc); return (and optionally write) the report.

        Returns the MetaWorld report format (`suites.metaworld`) with "suite": "ogbench-scene", the subtasks
        as "tasks", "instruction_swap": `swap_report` | None, "embodiment", and "chains": {"episodes_per_task", "avg_len",
        "success", "per_task": {"task<k>": {"subtasks", "completed": [per episode], "avg_len", "success"}}}
        | None (`chain_tasks`: the OGBench eval task ids, default all five), and "calvin": the CALVIN-protocol
        section (`dit_policy.eval.chains.run_chains`) | None.
        """
        o = options
        subtasks = self.resolve_tasks(o.tasks)
        self.check_options(o)
        episodes_per_task, seed = o.episodes_per_task, o.seed
        max_steps = self.max_steps if o.max_steps is None else int(o.max_steps)
        task_ids = tuple(CHAIN_TASK_IDS if chain_tasks is None else chain_tasks)
        bad = [t for t in task_ids if t not in og.EVAL_TASKS]
        if bad:
            raise ValueError(f"unknown OGBench eval task id(s) {bad}, expected some of {list(CHAIN_TASK_IDS)}")
        robot = self.policy_embodiment(policy)["name"]  # the state layout the policy was trained on
        with use_embodiment(policy, robot):  # a multi-robot policy: the UR5e's cameras
            unknown = [c for c in getattr(policy, "cameras", None) or [] if c not in og.CAMERAS]
        if unknown:
            raise ValueError(
                f"the policy's UR5e camera(s) {unknown} are not OGBench scene cameras {list(og.CAMERAS)}"
            )
        with use_embodiment(policy, robot):
            views = policy_views(policy)
        video_view = (o.video_camera or (views[0][0] if views else VIDEO_CAMERA),
                      int(o.video_size or (views[0][1] if views else DEFAULT_VIDEO_SIZE)))
        kinds = ["main"] + (["heldout"] if o.heldout else []) + (["swap", "swap_scene"] if o.swap else [])
        kinds += ["chains"] if o.chains and task_ids else []
        kinds += ["calvin"] if o.calvin_chains else []
        calvin = None
        t_start = time.perf_counter()
        wall: dict[str, float] = {}
        runs: dict[str, list] = {}
        backend = self.make_backend(og.layout_of(robot))
        with use_embodiment(policy, robot), EnvPool(o.workers, backend=backend) as pool:
            for kind in kinds:
                t0 = time.perf_counter()
                if kind == "calvin":
                    from dit_policy.eval.chains import run_chains

                    calvin = run_chains(policy, pool, o.calvin_chains, seed, o.out_dir, None,
                                        o.max_concurrent or self.default_max_concurrent, o.progress, o.checkpoint)
                    wall[kind] = time.perf_counter() - t0
                    continue
                if kind == "chains":
                    episodes = build_chain_episodes(task_ids, episodes_per_task, seed)
                elif kind in ("swap", "swap_scene"):
                    check = "told" if kind == "swap" else "scene"
                    episodes = build_swap_episodes(subtasks, episodes_per_task, seed, check)
                else:
                    split = "heldout" if kind == "heldout" else "train"
                    episodes = build_subtask_episodes(subtasks, episodes_per_task, seed, split)
                record = _first_of_each(episodes, o.videos) if o.videos and kind in ("main", "chains") else None
                runs[kind] = run_episodes(
                    policy,
                    episodes,
                    pool=pool,
                    max_concurrent=o.max_concurrent or self.default_max_concurrent,
                    max_steps=max_steps,
                    progress=o.progress,
                    desc=f"{self.name} {kind}",
                    record=record,
                    video_view=video_view if record else None,
                )
                wall[kind] = time.perf_counter() - t0
        wall["total"] = time.perf_counter() - t_start

        report = base_report(self.name, subtasks, runs, episodes_per_task, o.checkpoint, seed, max_steps)
        report["embodiment"] = robot
        if "swap" in runs:
            report["instruction_swap"] = swap_report(subtasks, runs["swap"], runs["swap_scene"])
        report["chains"] = None
        if "chains" in runs:
            per_task: dict[str, Any] = {}
            for task_id in task_ids:
                name = chain_env_task(task_id)
                rs = [r for r in runs["chains"] if r.env_task == name]
                per_task[name] = {
                    "subtasks": og.eval_task_subtasks(task_id),
                    "completed": [r.completed for r in rs],
                    "avg_len": mean([r.completed for r in rs]),
                    "success": mean([r.success for r in rs]),
                }
            report["chains"] = {
                "episodes_per_task": episodes_per_task,
                "avg_len": mean([r.completed for r in runs["chains"]]),
                "success": mean([r.success for r in runs["chains"]]),
                "per_task": per_task,
            }
        report["calvin"] = calvin
        report["wall_s"] = wall
        report["videos"] = {}
        if o.videos and o.out_dir is not None:  # the first `videos` episodes of each subtask and chain task
            for kind in ("main", "chains"):
                seen: dict[str, int] = {}
                for r in runs.get(kind, []):
                    if r.frames is None:
                        continue
                    i = seen[r.env_task] = seen.get(r.env_task, -1) + 1
                    rel = f"videos/{video_name(r.env_task, i, r.instruction, r.success)}"
                    write_video(os.path.join(o.out_dir, rel), r.frames, o.video_fps)
                    report["videos"].setdefault(r.env_task, []).append(rel)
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
        if o.out_dir is not None:
            write_report(report, o.out_dir)
        return report


SUITE = OGBenchSceneSuite()


def evaluate_ogbench(policy: Any, chain_tasks: Sequence[int] | None = None, **options: Any) -> dict[str, Any]:
    """`SUITE.evaluate(policy, EvalOptions(**options), chain_tasks)`: the suite with a subset of the chains."""
    return SUITE.evaluate(policy, EvalOptions(**options), chain_tasks)
