"""OGBench `scene-v0` (UR5e + Robotiq 2F-85) helpers shared by demo generation and evaluation.

One place defines: how the scene env is built (directly, without `ogbench.make_env_and_datasets`, which
downloads datasets), how a reset is seeded, the embodiment spec, the subtask vocabulary with its language
(train and held-out paraphrases), a success check per subtask read from the simulator state, which
subtasks are feasible in a given scene, and how OGBench's five evaluation tasks map onto chains of our
subtasks. How one subtask is driven by OGBench's scripted oracles is `dit_policy.envs.ogbench_oracle`.

The scene: one cube, two buttons, a drawer and a sliding window. Each button toggles a lock: button 0
(the left one, nearer the drawer) locks/unlocks the drawer, button 1 (the right one) the window; a
locked drawer or window does not move. "Left" and "right" are as seen from the env's `front` camera
(image right = world +y), which is also where the drawer (left) and the window (right) are.

Subtasks (12):
    open_drawer / close_drawer, open_window / close_window      (need the lock released)
    unlock_drawer / lock_drawer, unlock_window / lock_window    (press the button; it toggles a state)
    put_cube_in_drawer                                          (drawer open, cube on the table)
    move_cube_left / move_cube_middle / move_cube_right         (cube to one of three named table spots)

The env runs in OGBench's `data_collection` mode, whose observation info carries the oracle targets
(`privileged/target_*`); `set_subtask_target` writes those targets for one of our subtasks. The oracles
draw from NumPy's global RNG, so `ogbench_oracle.seeded_global_rng` wraps every oracle call with a
per-episode seed.
Train and eval reset seeds come from disjoint integer ranges, so an evaluation never replays a demo scene.

Cameras (`CAMERAS`): the scene's MuJoCo cameras `front` (the view of OGBench's state-based envs) and
`front_pixels` (closer, the view of OGBench's pixel envs). `make_renderer(env, cameras, size)` renders them
offscreen with the fast flags of `dit_policy.envs.render`; both come out upright. The scene keeps its
state-env colours (OGBench's pixel envs recolour the gripper and make the arm translucent) and the oracle
target markers stay hidden.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

# the embodiment and its state layouts live in ogbench_state; they are part of this module's interface too
from dit_policy.envs.ogbench_state import (  # noqa: F401
    ACTION_NAMES,
    EMBODIMENT,
    RELATIVE_NAMES,
    STATE_LAYOUTS,
    STATE_NAMES,
    embodiment,
    layout_of,
    layout_state,
    relative_state,
)
from dit_policy.envs.render import preload_triton

ENV_NAMES: tuple[str, ...] = ("scene",)

# --- subtask vocabulary -------------------------------------------------------------------------------

# Named table spots for the cube (world x, y; resting z = 0.02). Spaced 9 cm apart, so the 4 cm success
# balls are disjoint; "right" is within 1 cm of the cube goal of OGBench task 3 (0.40, 0.15). The left spot
# keeps 4 cm from the handle of the open drawer (y = -0.08).
CUBE_SPOTS: dict[str, tuple[float, float]] = {
    "left": (0.40, -0.03),
    "middle": (0.40, 0.06),
    "right": (0.40, 0.15),
}
CUBE_Z = 0.02
CUBE_TOLERANCE = 0.04  # OGBench's own cube success radius
# Where the cube is put in the drawer, relative to the drawer handle (world y): -0.14 lands 2.4 cm from
# OGBench's in-drawer goal (y = -0.356 with the drawer closed) and 2.4 cm from the drawer's front wall.
DRAWER_CUBE_OFFSET_Y = -0.14
DRAWER_CUBE_X = 0.33
DRAWER_CUBE_Z = 0.07  # where the cube's center rests on the drawer floor (the Markov oracle needs 2 cm)
DRAWER_OPEN, DRAWER_CLOSED = -0.16, 0.0  # drawer_slide joint range
WINDOW_OPEN, WINDOW_CLOSED = 0.2, 0.0  # window_slide joint range
SLIDE_TOLERANCE = 0.04  # OGBench's own drawer/window success tolerance

SUBTASKS: tuple[str, ...] = (
    "open_drawer",
    "close_drawer",
    "open_window",
    "close_window",
    "unlock_drawer",
    "lock_drawer",
    "unlock_window",
    "lock_window",
    "put_cube_in_drawer",
    "move_cube_left",
    "move_cube_middle",
    "move_cube_right",
)

# subtask -> OGBench oracle family ('cube', 'button', 'drawer', 'window')
ORACLE_FAMILY: dict[str, str] = {
    "open_drawer": "drawer",
    "close_drawer": "drawer",
    "open_window": "window",
    "close_window": "window",
    "unlock_drawer": "button",
    "lock_drawer": "button",
    "unlock_window": "button",
    "lock_window": "button",
    "put_cube_in_drawer": "cube",
    "move_cube_left": "cube",
    "move_cube_middle": "cube",
    "move_cube_right": "cube",
}

# subtask -> (train paraphrases, held-out paraphrases). Held-out ones never appear in demonstrations.
INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "open_drawer": (
        ("open the drawer", "pull the drawer open", "slide the drawer out"),
        ("pull out the drawer", "draw the drawer open"),
    ),
    "close_drawer": (
        ("close the drawer", "push the drawer shut", "slide the drawer closed"),
        ("shut the drawer", "push the drawer in"),
    ),
    "open_window": (
        ("open the window", "slide the window open", "push the window open"),
        ("move the window to open it", "slide open the window"),
    ),
    "close_window": (
        ("close the window", "slide the window closed", "push the window shut"),
        ("shut the window", "slide the window shut"),
    ),
    "unlock_drawer": (
        ("unlock the drawer", "press the left button to unlock the drawer", "release the drawer lock"),
        ("push the left button so the drawer can move", "free the drawer by pressing its button"),
    ),
    "lock_drawer": (
        ("lock the drawer", "press the left button to lock the drawer", "engage the drawer lock"),
        ("push the left button so the drawer stays shut", "secure the drawer with its button"),
    ),
    "unlock_window": (
        ("unlock the window", "press the right button to unlock the window", "release the window lock"),
        ("push the right button so the window can slide", "free the window by pressing its button"),
    ),
    "lock_window": (
        ("lock the window", "press the right button to lock the window", "engage the window lock"),
        ("push the right button so the window stays put", "secure the window with its button"),
    ),
    "put_cube_in_drawer": (
        ("put the cube in the drawer", "place the cube inside the drawer", "drop the cube into the drawer"),
        ("store the cube in the drawer", "move the cube into the open drawer"),
    ),
    "move_cube_left": (
        (
            "move the cube to the left",
            "put the cube on the left side of the table",
            "place the cube on the left",
        ),
        ("slide the cube over to the left", "take the cube to the left spot"),
    ),
    "move_cube_middle": (
        (
            "move the cube to the middle",
            "put the cube in the middle of the table",
            "place the cube in the center",
        ),
        ("bring the cube to the center spot", "set the cube down in the middle"),
    ),
    "move_cube_right": (
        (
            "move the cube to the right",
            "put the cube on the right side of the table",
            "place the cube on the right",
        ),
        ("slide the cube over to the right", "take the cube to the right spot"),
    ),
}

# The MuJoCo cameras of the scene model, in model order (both upright: image right is world +y).
CAMERAS: tuple[str, ...] = ("front", "front_pixels")

_SEED_STRIDE = 10_000_000  # episodes per (split, seed) can never collide below this
_SEED_OFFSET = {"train": 0, "eval": 1_000_000_000}


def instructions(subtask: str, split: str = "train") -> tuple[str, ...]:
    """The paraphrases of `subtask` of `split` ('train' or 'heldout')."""
    if subtask not in INSTRUCTIONS:
        raise ValueError(f"unknown OGBench scene subtask '{subtask}', expected one of {list(SUBTASKS)}")
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got '{split}'")
    return INSTRUCTIONS[subtask][0 if split == "train" else 1]


def episode_seed(split: str, seed: int, episode: int) -> int:
    """Reset seed for (split, seed, episode). Train and eval ranges are disjoint by construction."""
    if split not in _SEED_OFFSET:
        raise ValueError(f"split must be 'train' or 'eval', got '{split}'")
    if not 0 <= episode < _SEED_STRIDE or not 0 <= seed < 99:
        raise ValueError(
            f"episode must be in [0, {_SEED_STRIDE}) and seed in [0, 99), got {episode=} {seed=}"
        )
    return _SEED_OFFSET[split] + seed * _SEED_STRIDE + episode


# --- env ----------------------------------------------------------------------------------------------


def make_env(env: str = "scene", mode: str = "data_collection"):
    """An OGBench scene env (the class behind `scene-v0`), built without downloading any dataset.

    `mode='data_collection'` (default) randomizes the scene at reset and exposes the oracle targets in the
    info dict; `mode='task'` is OGBench's evaluation mode (`reset(env, seed, task_id=1..5)`). Episodes never
    terminate or truncate on their own: callers enforce their own step limits.
    """
    if env not in ENV_NAMES:
        raise ValueError(f"unknown OGBench env '{env}', expected one of {list(ENV_NAMES)}")
    if mode not in ("data_collection", "task"):
        raise ValueError(f"mode must be 'data_collection' or 'task', got '{mode}'")
    # dm_control (imported by OGBench) opens EGL at import when MUJOCO_GL=egl, and importing triton after
    # that crashes Mesa's software driver: triton goes first (see dit_policy.envs.render).
    preload_triton()
    with warnings.catch_warnings():  # importing mujoco.viewer warns when there is no X display
        warnings.filterwarnings("ignore", message=".*DISPLAY.*")
        from ogbench.manipspace.envs.scene_env import SceneEnv

    return SceneEnv(env_type="scene", terminate_at_goal=False, mode=mode, visualize_info=False)


def reset(env, seed: int, task_id: int | None = None) -> tuple[np.ndarray, dict]:
    """Reset `env` to the scene determined by `seed` (and OGBench eval task `task_id` in task mode).

    Returns (state [40] float32, info). In data-collection mode the scene (arm pose, cube pose, button
    states, drawer and window positions) is random given `seed`.
    """
    options = None if task_id is None else {"task_id": int(task_id)}
    with warnings.catch_warnings():  # task mode samples gymnasium's float64 Box, which warns about it
        warnings.filterwarnings("ignore", message=".*precision lowered.*")
        ob, info = env.reset(seed=int(seed), options=options)
    return ob.astype(np.float32), info


def step(env, action: np.ndarray) -> tuple[np.ndarray, dict]:
    """Step with an action clipped to [-1, 1]. Returns (state [40] float32, info)."""
    ob, _, _, _, info = env.step(np.clip(action, -1.0, 1.0))
    return ob.astype(np.float32), info


def make_renderer(env, cameras: list[str], size: int = 128, fast: bool = True):
    """An offscreen renderer (`dit_policy.envs.render.CameraRenderer`) of `cameras` of a scene env.

    The scene model is compiled at the env's first reset (and never recompiled), so an env that was never
    reset is reset here first; callers reset it to their own seed afterwards anyway.
    """
    from dit_policy.envs.render import CameraRenderer

    os.environ.setdefault("MUJOCO_GL", "egl")
    u = env.unwrapped
    if u._model is None:
        reset(env, 0)
    return CameraRenderer(u._model, u._data, list(cameras), size, fast, label="OGBench scene")


@dataclass(frozen=True)
class SceneState:
    """The task-relevant part of the simulator state."""

    cube_pos: np.ndarray  # [3] world xyz
    button_states: tuple[int, int]  # 1 = unlocked (drawer, window)
    drawer_pos: float  # drawer_slide qpos in [-0.16 (open), 0 (closed)]
    window_pos: float  # window_slide qpos in [0 (closed), 0.2 (open)]
    cube_in_drawer: bool


def scene_state(env) -> SceneState:
    """Read the scene state of an OGBench scene env (any mode)."""
    u = env.unwrapped
    cube = u._data.joint("object_joint_0").qpos[:3].copy()
    in_drawer = bool(u._is_in_drawer(cube)) and cube[2] < 0.1  # resting inside, not held above it
    return SceneState(
        cube_pos=cube,
        button_states=(int(u._cur_button_states[0]), int(u._cur_button_states[1])),
        drawer_pos=float(u._data.joint("drawer_slide").qpos[0]),
        window_pos=float(u._data.joint("window_slide").qpos[0]),
        cube_in_drawer=in_drawer,
    )


def set_scene(
    env,
    cube_xyz: np.ndarray | None = None,
    button_states: tuple[int, int] | None = None,
    drawer_pos: float | None = None,
    window_pos: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Overwrite parts of the scene (the rest stays); returns the new (state [40] float32, info).

    Velocities of the moved objects are zeroed and the cube keeps its orientation. Used to start a
    subtask from a chosen configuration, e.g. an OGBench eval task's initial scene in data-collection mode.
    """
    import mujoco

    u = env.unwrapped
    data = u._data
    if cube_xyz is not None:
        data.joint("object_joint_0").qpos[:3] = np.asarray(cube_xyz, dtype=np.float64)
        data.joint("object_joint_0").qvel[:] = 0.0
    if drawer_pos is not None:
        data.joint("drawer_slide").qpos[0] = float(np.clip(drawer_pos, DRAWER_OPEN, DRAWER_CLOSED))
        data.joint("drawer_slide").qvel[0] = 0.0
    if window_pos is not None:
        data.joint("window_slide").qpos[0] = float(np.clip(window_pos, WINDOW_CLOSED, WINDOW_OPEN))
        data.joint("window_slide").qvel[0] = 0.0
    if button_states is not None:
        u._cur_button_states = np.array(button_states, dtype=int)
    u._apply_button_states()  # also runs mj_forward
    mujoco.mj_forward(u._model, data)
    u.pre_step()  # refresh the 'previous' info that the button toggling compares against
    return u.compute_observation().astype(np.float32), u.compute_ob_info()


def _cube_at(state: SceneState, spot: str) -> bool:
    x, y = CUBE_SPOTS[spot]
    return bool(np.linalg.norm(state.cube_pos - np.array([x, y, CUBE_Z])) <= CUBE_TOLERANCE)


def subtask_success(env_or_state, subtask: str) -> bool:
    """Whether `subtask` is achieved in the current scene (an env, or a `SceneState`)."""
    s = env_or_state if isinstance(env_or_state, SceneState) else scene_state(env_or_state)
    checks = {
        "open_drawer": lambda: s.drawer_pos <= DRAWER_OPEN + SLIDE_TOLERANCE,
        "close_drawer": lambda: s.drawer_pos >= DRAWER_CLOSED - SLIDE_TOLERANCE,
        "open_window": lambda: s.window_pos >= WINDOW_OPEN - SLIDE_TOLERANCE,
        "close_window": lambda: s.window_pos <= WINDOW_CLOSED + SLIDE_TOLERANCE,
        "unlock_drawer": lambda: s.button_states[0] == 1,
        "lock_drawer": lambda: s.button_states[0] == 0,
        "unlock_window": lambda: s.button_states[1] == 1,
        "lock_window": lambda: s.button_states[1] == 0,
        "put_cube_in_drawer": lambda: s.cube_in_drawer,
        "move_cube_left": lambda: _cube_at(s, "left"),
        "move_cube_middle": lambda: _cube_at(s, "middle"),
        "move_cube_right": lambda: _cube_at(s, "right"),
    }
    if subtask not in checks:
        raise ValueError(f"unknown OGBench scene subtask '{subtask}', expected one of {list(SUBTASKS)}")
    return bool(checks[subtask]())


def feasible_subtasks(env_or_state) -> list[str]:
    """Subtasks that can be started now and are not already achieved, in `SUBTASKS` order.

    Drawer/window motion needs its lock released; the cube is only picked from the table (as in OGBench's
    own data collection, a cube in the drawer stays there); it goes into the drawer only when the drawer is
    open.
    """
    s = env_or_state if isinstance(env_or_state, SceneState) else scene_state(env_or_state)
    drawer_free, window_free = s.button_states[0] == 1, s.button_states[1] == 1
    cube_on_table = not s.cube_in_drawer
    allowed = {
        "open_drawer": drawer_free,
        "close_drawer": drawer_free,
        "open_window": window_free,
        "close_window": window_free,
        "unlock_drawer": True,
        "lock_drawer": True,
        "unlock_window": True,
        "lock_window": True,
        "put_cube_in_drawer": cube_on_table and subtask_success(s, "open_drawer"),
        "move_cube_left": cube_on_table,
        "move_cube_middle": cube_on_table,
        "move_cube_right": cube_on_table,
    }
    return [t for t in SUBTASKS if allowed[t] and not subtask_success(s, t)]


def is_healthy(env) -> bool:
    """OGBench's data-collection health check: the cube stays on the table or inside the drawer."""
    x, y, z = scene_state(env).cube_pos
    if y >= 0.29 or not 0.0 < x < 0.8:
        return False
    return not (y <= -0.3 and (z < 0.06 or z > 0.08))  # far left is only allowed inside the drawer


def set_subtask_target(env, subtask: str, rng: np.random.Generator) -> dict:
    """Point the env's oracle targets (`privileged/target_*`) at `subtask`; return the fresh info dict.

    Mirrors `SceneEnv.set_new_target`, but for a chosen subtask instead of a random one. `rng` draws the
    cube's target yaw and a +-5 mm jitter of the cube target.
    """
    import mujoco
    from ogbench.manipspace import lie

    u = env.unwrapped
    if u._mode != "data_collection":
        raise ValueError("set_subtask_target needs an env in 'data_collection' mode (oracle targets)")
    family = ORACLE_FAMILY.get(subtask)
    if family is None:
        raise ValueError(f"unknown OGBench scene subtask '{subtask}', expected one of {list(SUBTASKS)}")
    u._target_task = family
    if family == "cube":
        u._target_block = 0
        if subtask == "put_cube_in_drawer":
            handle_y = u._data.site_xpos[u._drawer_site_id][1]
            pos = np.array([DRAWER_CUBE_X, handle_y + DRAWER_CUBE_OFFSET_Y, DRAWER_CUBE_Z])
        else:
            x, y = CUBE_SPOTS[subtask.removeprefix("move_cube_")]
            pos = np.array([x, y, CUBE_Z])
        pos[:2] += rng.uniform(-0.005, 0.005, size=2)
        yaw = rng.uniform(0, 2 * np.pi)
        mocap = u._cube_target_mocap_ids[0]
        u._data.mocap_pos[mocap] = pos
        u._data.mocap_quat[mocap] = lie.SO3.from_z_radians(yaw).wxyz
    elif family == "button":
        button = 0 if subtask.endswith("drawer") else 1
        u._target_button = button
        u._target_button_states[button] = 1 if subtask.startswith("unlock") else 0
    elif family == "drawer":
        u._target_drawer_pos = DRAWER_OPEN if subtask == "open_drawer" else DRAWER_CLOSED
        u._model.site("drawer_handle_center_target").pos[1] = u._target_drawer_pos
    else:
        u._target_window_pos = WINDOW_OPEN if subtask == "open_window" else WINDOW_CLOSED
        u._model.site("window_handle_center_target").pos[0] = u._target_window_pos
    mujoco.mj_kinematics(u._model, u._data)
    return u.compute_ob_info()


# --- OGBench's evaluation tasks -----------------------------------------------------------------------

# task_id -> (OGBench task name, what the goal asks, our subtask chain from the task's initial scene).
# Every chain was checked by driving our oracles from the task's initial state and scoring the final state
# with OGBench's own success rule (all objects within tolerance of the goal), see tests/envs/test_ogbench.py.
EVAL_TASKS: dict[int, tuple[str, str, tuple[str, ...] | None]] = {
    1: (
        "task1_open",
        "drawer and window unlocked; open the drawer and the window (cube stays)",
        ("open_drawer", "open_window"),
    ),
    2: (
        "task2_unlock_and_lock",
        "both locked, drawer and window open; close both and lock both again",
        ("unlock_drawer", "close_drawer", "lock_drawer", "unlock_window", "close_window", "lock_window"),
    ),
    3: (
        "task3_rearrange_medium",
        "cube from (0.40,-0.05) to (0.40,0.15), open the unlocked drawer, unlock and close the window",
        ("move_cube_right", "open_drawer", "unlock_window", "close_window"),
    ),
    4: (
        "task4_put_in_drawer",
        "unlock the drawer, put the cube in it, close it; the drawer stays unlocked",
        ("unlock_drawer", "open_drawer", "put_cube_in_drawer", "close_drawer"),
    ),
    5: (
        "task5_rearrange_hard",
        "cube into the closed and re-locked drawer, window open and re-locked",
        (
            "unlock_drawer",
            "open_drawer",
            "put_cube_in_drawer",
            "close_drawer",
            "lock_drawer",
            "unlock_window",
            "open_window",
            "lock_window",
        ),
    ),
}


def eval_task_subtasks(task_id: int) -> list[str] | None:
    """The chain of our subtasks that solves OGBench scene task `task_id` (1..5), or None if there is none."""
    if task_id not in EVAL_TASKS:
        raise ValueError(f"OGBench scene task_id must be in {sorted(EVAL_TASKS)}, got {task_id}")
    chain = EVAL_TASKS[task_id][2]
    return None if chain is None else list(chain)


def eval_task_instructions(task_id: int, split: str = "heldout", index: int = 0) -> list[str] | None:
    """The chain of `eval_task_subtasks(task_id)` as instructions (paraphrase `index` of `split`)."""
    chain = eval_task_subtasks(task_id)
    if chain is None:
        return None
    return [instructions(t, split)[index % len(instructions(t, split))] for t in chain]


def eval_task_info(task_id: int) -> dict:
    """OGBench's definition of scene task `task_id`: {'task_name', 'init': {...}, 'goal': {...}}.

    `init`/`goal` hold block_xyzs [1, 3], button_states [2], drawer_pos and window_pos.
    """
    if task_id not in EVAL_TASKS:
        raise ValueError(f"OGBench scene task_id must be in {sorted(EVAL_TASKS)}, got {task_id}")
    from ogbench.manipspace.envs.scene_env import SceneEnv

    holder = type("_TaskHolder", (), {"_reward_task_id": None})()
    SceneEnv.set_tasks(holder)  # only fills `task_infos`; no simulator needed
    return holder.task_infos[task_id - 1]


def set_eval_task_scene(env, task_id: int) -> tuple[np.ndarray, dict]:
    """Put a data-collection env into the initial scene of OGBench task `task_id` (arm pose unchanged)."""
    init = eval_task_info(task_id)["init"]
    return set_scene(
        env,
        cube_xyz=init["block_xyzs"][0],
        button_states=tuple(int(b) for b in init["button_states"]),
        drawer_pos=init["drawer_pos"],
        window_pos=init["window_pos"],
    )


def eval_task_goal_reached(env, task_id: int) -> bool:
    """OGBench's success rule for task `task_id`, from the scene state of an env in any mode.

    Cube within 4 cm of its goal, both button states equal, drawer and window within 4 cm of their goals.
    """
    goal = eval_task_info(task_id)["goal"]
    s = scene_state(env)
    return bool(
        np.linalg.norm(s.cube_pos - goal["block_xyzs"][0]) <= CUBE_TOLERANCE
        and tuple(int(b) for b in goal["button_states"]) == s.button_states
        and abs(s.drawer_pos - goal["drawer_pos"]) <= SLIDE_TOLERANCE
        and abs(s.window_pos - goal["window_pos"]) <= SLIDE_TOLERANCE
    )


# Scene changes after the reset that make each subtask feasible and not yet achieved (the rest of the
# random scene stays); shared by the oracle tests and the ogbench-scene evaluation suite.
PREREQUISITES: dict[str, dict] = {
    "open_drawer": {"button_states": (1, 1), "drawer_pos": 0.0},
    "close_drawer": {"button_states": (1, 1), "drawer_pos": -0.16},
    "open_window": {"button_states": (1, 1), "window_pos": 0.0},
    "close_window": {"button_states": (1, 1), "window_pos": 0.2},
    "unlock_drawer": {"button_states": (0, 0)},
    "lock_drawer": {"button_states": (1, 1)},
    "unlock_window": {"button_states": (0, 0)},
    "lock_window": {"button_states": (1, 1)},
    "put_cube_in_drawer": {"drawer_pos": -0.16, "cube_xyz": (0.35, 0.05, 0.02)},
    "move_cube_left": {"cube_xyz": (0.35, 0.12, 0.02)},
    "move_cube_middle": {"cube_xyz": (0.35, -0.04, 0.02)},
    "move_cube_right": {"cube_xyz": (0.35, 0.0, 0.02)},
}
