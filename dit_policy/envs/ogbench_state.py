"""The UR5e of OGBench `scene-v0` as a dit-policy embodiment, and its state layouts.

STATE_NAMES / ACTION_NAMES / EMBODIMENT   OGBench's own 40-d observation and 5-d action ("ur5e_ogbench_scene").
STATE_LAYOUTS, embodiment(layout)        "scene" (that observation) | "relative" (+ `RELATIVE_NAMES`, 51-d) |
                                         "proprio" (the arm and gripper only, `PROPRIO_NAMES`, 19-d).
relative_state, layout_state             the layouts computed from the 40-d state (no simulator needed).
"""

from __future__ import annotations

import numpy as np

from dit_policy.envs import layouts

STATE_NAMES: list[str] = (
    [f"joint_pos_{i}" for i in range(6)]  # UR5e joint angles (rad)
    + [f"joint_vel_{i}" for i in range(6)]  # rad/s
    + [f"eef_{a}_x10" for a in "xyz"]  # (pinch-site position - (0.425, 0, 0)) * 10
    + ["eef_yaw_cos", "eef_yaw_sin"]
    + ["gripper_opening_x3", "gripper_contact"]  # opening in [0, 1] * 3; contact force / 50 in [0, 1]
    + [f"cube_{a}_x10" for a in "xyz"]  # (cube position - (0.425, 0, 0)) * 10
    + [f"cube_quat_{a}" for a in "wxyz"]
    + ["cube_yaw_cos", "cube_yaw_sin"]
    + [
        name
        for i in range(2)  # button 0 locks the drawer, button 1 the window; state 1 = unlocked
        for name in (f"button{i}_state0", f"button{i}_state1", f"button{i}_pos_x120", f"button{i}_vel")
    ]
    + ["drawer_pos_x18", "drawer_vel", "window_pos_x15", "window_vel"]
)
ACTION_NAMES: list[str] = ["delta_x", "delta_y", "delta_z", "delta_yaw", "delta_gripper"]

EMBODIMENT: dict = {
    "name": "ur5e_ogbench_scene",
    "state_dim": 40,
    "action_dim": 5,
    "state_names": STATE_NAMES,
    "action_names": ACTION_NAMES,
    "fps": 20,  # control_timestep 0.05 s (25 physics steps of 2 ms)
    # normalized to [-1, 1]; 1 = +5 cm in x/y/z, +0.3 rad yaw, +1.0 gripper opening per step
    "action_space": "delta_eef_xyz_yaw+delta_gripper",
    "cameras": [],
}
assert len(STATE_NAMES) == EMBODIMENT["state_dim"]

# State layouts: "scene" is OGBench's own 40-d observation (arm, cube, buttons, drawer, window; task-independent).
# "relative" appends where the cube and the two handles are relative to the gripper (`relative_state`): the
# same information, but the reach a subtask starts with becomes one input instead of a difference of two.
# "proprio" keeps the robot's own 19 dims (joints, effector, gripper): with a camera, the cube, buttons, drawer
# and window reach the policy only through the images, as on a real robot without object tracking.
STATE_LAYOUTS: tuple[str, ...] = ("scene", "relative", "proprio")
PROPRIO_DIM = 19
PROPRIO_NAMES: list[str] = STATE_NAMES[:PROPRIO_DIM]
assert PROPRIO_NAMES[-1] == "gripper_contact" and not any(n.startswith("cube") for n in PROPRIO_NAMES)
RELATIVE_NAMES: list[str] = (
    [f"cube_minus_eef_{a}_x10" for a in "xyz"]
    + ["cube_eef_yaw_cos4", "cube_eef_yaw_sin4"]  # 4 x (cube yaw - gripper yaw): the cube is 4-fold symmetric
    + [f"drawer_handle_minus_eef_{a}_x10" for a in "xyz"]
    + [f"window_handle_minus_eef_{a}_x10" for a in "xyz"]
)
# Handle centres (sites drawer_handle_center, window_handle_center) as functions of the slide joints, measured
# on the scene model: drawer (0.3303, -0.24 - drawer_pos, 0.08), window (0.286 + window_pos, 0.225, 0.237).
_DRAWER_HANDLE = (0.3303, -0.24, 0.08)
_WINDOW_HANDLE = (0.286, 0.225, 0.237)


def embodiment(layout: str = "scene") -> dict:
    """The embodiment spec of a state layout: "ur5e_ogbench_scene" (40-d), "ur5e_ogbench_scene_relative" (51-d)
    or "ur5e_ogbench_scene_proprio" (19-d)."""
    if layouts.check_layout(layout, STATE_LAYOUTS, "OGBench") == "scene":
        return dict(EMBODIMENT)
    names = PROPRIO_NAMES if layout == "proprio" else STATE_NAMES + RELATIVE_NAMES
    return {**EMBODIMENT, "name": f"{EMBODIMENT['name']}_{layout}", "state_dim": len(names), "state_names": names}


def layout_of(name: str) -> str:
    """The state layout whose embodiment is named `name`; ValueError for another name."""
    return layouts.layout_of(name, STATE_LAYOUTS, embodiment, "OGBench scene")


def relative_state(state: np.ndarray) -> np.ndarray:
    """[..., 40] OGBench states -> [..., 51]: the state, then `RELATIVE_NAMES` computed from it (x10 units)."""
    state = np.asarray(state, np.float32)
    if state.shape[-1] != len(STATE_NAMES):
        raise ValueError(f"expected OGBench states [..., {len(STATE_NAMES)}], got shape {tuple(state.shape)}")
    eef, cube = state[..., 12:15], state[..., 19:22]  # (pos - (0.425, 0, 0)) * 10
    d_yaw = np.arctan2(state[..., 26], state[..., 25]) - np.arctan2(state[..., 16], state[..., 15])
    drawer_pos, window_pos = state[..., 36] / 18.0, state[..., 38] / 15.0
    center = np.array([0.425, 0.0, 0.0], np.float32)
    drawer = np.stack(np.broadcast_arrays(np.float32(_DRAWER_HANDLE[0]), _DRAWER_HANDLE[1] - drawer_pos,
                                          np.float32(_DRAWER_HANDLE[2])), -1)
    window = np.stack(np.broadcast_arrays(_WINDOW_HANDLE[0] + window_pos, np.float32(_WINDOW_HANDLE[1]),
                                          np.float32(_WINDOW_HANDLE[2])), -1)
    extra = [cube - eef, np.cos(4 * d_yaw)[..., None], np.sin(4 * d_yaw)[..., None],
             (drawer - center) * 10 - eef, (window - center) * 10 - eef]
    return np.concatenate([state, *(e.astype(np.float32) for e in extra)], -1)


def layout_state(layout: str, state: np.ndarray) -> np.ndarray:
    """OGBench 40-d state(s) [..., 40] in `layout`: unchanged for "scene", `relative_state` for "relative"
    ([..., 51]), the first `PROPRIO_DIM` dims for "proprio" ([..., 19])."""
    embodiment(layout)  # validates it
    if layout == "relative":
        return relative_state(state)
    state = np.asarray(state, np.float32)
    if state.shape[-1] != len(STATE_NAMES):
        raise ValueError(f"expected OGBench states [..., {len(STATE_NAMES)}], got shape {tuple(state.shape)}")
    return state[..., :PROPRIO_DIM] if layout == "proprio" else state
