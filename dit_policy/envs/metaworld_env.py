"""MetaWorld v3 (Sawyer) helpers shared by demo generation and evaluation.

One place defines: the MT10 task list (the wall tasks are in `dit_policy.envs.metaworld_wall`, MT50's list and
its 37 further tasks' instructions in `dit_policy.envs.metaworld_mt50`; the suites built on them are in
`dit_policy.eval.suites`), the language instructions (train paraphrases and held-out
paraphrases), how an environment is built with its goal observable, how a reset is seeded, each task's
episode step limit, and the scripted expert of each task. Train and eval reset seeds come from disjoint
integer ranges, so an evaluation never replays a goal seen in the demonstrations.

Camera frames come from `make_renderer(env, cameras, size)`: one offscreen OpenGL context per env (EGL by
default, so it runs headless on the CPU) that renders the named MuJoCo cameras at size x size, with
multisampling, shadows and reflections off (about 15x faster on the CPU), and the corner cameras turned
upright (`dit_policy.envs.render`, shared with the OGBench helpers).
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from dit_policy.envs import layouts
from dit_policy.envs.metaworld_mt50 import MT50_INSTRUCTIONS, MT50_TASKS
from dit_policy.envs.metaworld_wall import WALL_TASKS, RandomRouteExpert, classify_route
from dit_policy.envs.render import CameraRenderer, model_camera_names

MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

# task -> (train paraphrases, held-out paraphrases). Held-out ones never appear in demonstrations.
INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "reach-v3": (
        ("reach to the goal position", "move the gripper to the target", "reach the red goal"),
        ("bring the hand to the target point", "go to the goal location"),
    ),
    "push-v3": (
        ("push the puck to the goal", "slide the puck to the target", "push the block to the goal"),
        ("shove the puck onto the target", "move the puck to the goal by pushing"),
    ),
    "pick-place-v3": (
        ("pick up the puck and place it at the goal", "grasp the puck and put it on the target",
         "pick and place the puck at the goal"),
        ("lift the puck and set it down at the target", "take the puck to the goal through the air"),
    ),
    "door-open-v3": (
        ("open the door", "swing the door open", "pull the door open"),
        ("open the door by its handle", "make the door open"),
    ),
    "drawer-open-v3": (
        ("open the drawer", "pull the drawer open", "slide the drawer out"),
        ("pull out the drawer", "draw the drawer open"),
    ),
    "drawer-close-v3": (
        ("close the drawer", "push the drawer shut", "slide the drawer closed"),
        ("shut the drawer", "push the drawer in"),
    ),
    "button-press-topdown-v3": (
        ("press the button from the top", "push the button down", "press the button down from above"),
        ("push down on the button", "hit the button from above"),
    ),
    "peg-insert-side-v3": (
        ("insert the peg into the hole", "put the peg in the side hole", "slide the peg into the hole"),
        ("push the peg into the opening", "fit the peg into the hole from the side"),
    ),
    "window-open-v3": (
        ("open the window", "slide the window open", "push the window open"),
        ("move the window to open it", "slide open the window"),
    ),
    "window-close-v3": (
        ("close the window", "slide the window closed", "push the window shut"),
        ("shut the window", "slide the window shut"),
    ),
    # the wall tasks: no instruction names a route, so both routes are correct under every one of them
    "reach-wall-v3": (
        ("reach the goal behind the wall", "move the gripper past the wall to the target",
         "reach around the wall to the goal"),
        ("bring the hand to the target beyond the wall", "go to the goal on the far side of the wall"),
    ),
    "push-wall-v3": (
        ("push the puck past the wall to the goal", "slide the puck around the wall to the target",
         "move the puck along the table to the goal behind the wall"),
        ("shove the puck to the target on the far side of the wall",
         "get the puck past the wall onto the goal"),
    ),
    "pick-place-wall-v3": (
        ("pick up the puck and place it at the goal behind the wall",
         "carry the puck past the wall to the target",
         "grasp the puck and put it on the goal beyond the wall"),
        ("lift the puck and set it down at the target past the wall",
         "take the puck to the goal on the other side of the wall"),
    ),
}

INSTRUCTIONS.update(MT50_INSTRUCTIONS)  # the other 37 MT50 tasks (MT10's and the wall tasks' are above)

EXPERT_CLASS: dict[str, str] = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}

STATE_NAMES: list[str] = (
    [f"hand_{a}" for a in "xyz"]
    + ["gripper_dist"]
    + [f"obj1_pos_{a}" for a in "xyz"]
    + [f"obj1_quat_{a}" for a in "wxyz"]
    + [f"obj2_pos_{a}" for a in "xyz"]
    + [f"obj2_quat_{a}" for a in "wxyz"]
)
STATE_NAMES = STATE_NAMES + [f"prev_{n}" for n in STATE_NAMES] + [f"goal_{a}" for a in "xyz"]
ACTION_NAMES: list[str] = ["delta_x", "delta_y", "delta_z", "gripper"]

EMBODIMENT: dict = {
    "name": "sawyer_metaworld",
    "state_dim": 39,
    "action_dim": 4,
    "state_names": STATE_NAMES,
    "action_names": ACTION_NAMES,
    "fps": 80,  # MuJoCo dt 0.0025 s x frame_skip 5 = 12.5 ms per control step
    "action_space": "delta_eef_xyz+gripper",
    "cameras": [],
}

# State layouts: `full` is MetaWorld's own 39-D observation (hand, gripper, two objects' poses, the same 18 of
# the previous frame, the goal); `proprio` is what the robot itself senses, hand xyz and gripper opening now and
# one frame earlier (8-D, "sawyer_metaworld_proprio"): no object and no goal, which a policy must then see in
# its camera images.
STATE_LAYOUTS: tuple[str, ...] = ("full", "proprio")
PROPRIO_INDEX: tuple[int, ...] = (0, 1, 2, 3, 18, 19, 20, 21)


def check_layout(layout: str) -> str:
    return layouts.check_layout(layout, STATE_LAYOUTS, "MetaWorld")


def embodiment(layout: str = "full") -> dict:
    """The embodiment spec of a state layout (`STATE_LAYOUTS`); `EMBODIMENT` for full."""
    if check_layout(layout) == "full":
        return dict(EMBODIMENT)
    names = [STATE_NAMES[i] for i in PROPRIO_INDEX]
    return {**EMBODIMENT, "name": f"{EMBODIMENT['name']}_{layout}", "state_dim": len(names), "state_names": names}


def layout_of(name: str) -> str:
    """The state layout of embodiment `name`; ValueError for another robot's."""
    return layouts.layout_of(name, STATE_LAYOUTS, embodiment, "MetaWorld")


def layout_state(layout: str, state: np.ndarray) -> np.ndarray:
    """Full 39-D states [..., 39] in `layout`: [..., 39] (full) or [..., 8] (proprio)."""
    return state if check_layout(layout) == "full" else state[..., list(PROPRIO_INDEX)]


MAX_EPISODE_STEPS = 200
# the wall tasks' routes are long: their experts take up to ~160 steps on the far (right) route
WALL_MAX_EPISODE_STEPS = 300
_SEED_STRIDE_TASK = 1_000_000  # episodes per task and split can never collide below this
_SEED_OFFSET = {"train": 0, "eval": 1_000_000_000}
# A task's seed index: MT10 in sorted order (0-9, the seeds every MT10 dataset was made with), then the wall
# tasks. Each group of 10 tasks gets its own 2e9 block above the MT10 one, so no two tasks share a reset seed
# and train stays disjoint from eval (all seeds < 2**32, which env.seed accepts).
_SEED_TASKS: tuple[str, ...] = (*sorted(MT10_TASKS), *WALL_TASKS)
_SEED_GROUP = 2_000_000_000
# The other 37 MT50 tasks (in MT50 order) get one compact block above both groups: 10,000 episodes per
# (split, seed, task) slot, 40 task slots, so its seeds span [4.0e9, 4.08e9) (< 2**32, and disjoint).
_COMPACT_SEED_TASKS: tuple[str, ...] = tuple(t for t in MT50_TASKS if t not in _SEED_TASKS)
_COMPACT_SEED_BASE = 4_000_000_000
_COMPACT_SLOTS = 40


def max_episode_steps(task: str) -> int:
    """The env step limit of one episode of `task` (demo generation and evaluation)."""
    return WALL_MAX_EPISODE_STEPS if task in WALL_TASKS else MAX_EPISODE_STEPS


def episode_seed(split: str, seed: int, task: str, episode: int) -> int:
    """Reset seed for (split, seed, task, episode). Train and eval ranges are disjoint by construction."""
    if split not in _SEED_OFFSET:
        raise ValueError(f"split must be 'train' or 'eval', got '{split}'")
    if not 0 <= episode < 10_000 or not 0 <= seed < 99:
        raise ValueError(f"episode must be in [0, 10000) and seed in [0, 99), got {episode=} {seed=}")
    if task in _COMPACT_SEED_TASKS:
        split_seed = (0 if split == "train" else 99) + seed  # (split, seed) -> [0, 198)
        slot = split_seed * _COMPACT_SLOTS + _COMPACT_SEED_TASKS.index(task)
        return _COMPACT_SEED_BASE + slot * 10_000 + episode
    if task not in _SEED_TASKS:
        raise ValueError(f"unknown MetaWorld task '{task}'")
    group, task_idx = divmod(_SEED_TASKS.index(task), 10)
    return (group * _SEED_GROUP + _SEED_OFFSET[split] + seed * 10 * _SEED_STRIDE_TASK
            + task_idx * _SEED_STRIDE_TASK + episode)


def make_env(task: str, render: bool = False):
    """A goal-observable MetaWorld v3 env for `task` whose resets are driven by `reset(env, seed)`.

    `render=True` makes offscreen rendering headless by default (`MUJOCO_GL=egl` unless already set) before
    MuJoCo is imported; `make_renderer` does the same, so it is only needed when MuJoCo's own renderer is used.
    """
    if render:
        os.environ.setdefault("MUJOCO_GL", "egl")
    import metaworld  # imported lazily: building the env module is slow

    envs = metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    key = f"{task}-goal-observable"
    if key not in envs:
        raise ValueError(f"unknown MetaWorld task '{task}'")
    env = envs[key]()
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.max_path_length = 10_000  # our runner enforces its own episode limit
    return env


def reset(env, seed: int) -> np.ndarray:
    """Reset `env` to the object/goal layout determined by `seed`. Returns the float32 state [39].

    MetaWorld moves the goal marker (site "goal") after its last kinematics pass, so until the first step a
    frame would draw it where the previous episode's goal was; one kinematics pass (positions only: no
    dynamics, the state and every later step unchanged) puts it at this episode's goal before frame 0."""
    import mujoco

    env.seed(int(seed))
    obs, _ = env.reset()
    mujoco.mj_kinematics(env.model, env.data)
    return obs.astype(np.float32)


def step(env, action: np.ndarray) -> tuple[np.ndarray, bool]:
    """Step with an action clipped to [-1, 1]. Returns (state [39] float32, success)."""
    obs, _, _, _, info = env.step(np.clip(action, -1.0, 1.0))
    return obs.astype(np.float32), bool(info["success"])


def route_rollout(env, task: str, controller, seed: int) -> tuple[bool, int, str]:
    """Run `controller` (get_action(state) -> action) from reset `seed` until success or the task's step
    limit. Returns (success, steps taken, the hand trajectory's route by `classify_route`)."""
    obs = reset(env, seed)
    hand = [obs[:3]]
    ok = False
    for _ in range(max_episode_steps(task)):
        obs, ok = step(env, controller.get_action(obs))
        hand.append(obs[:3])
        if ok:
            break
    return ok, len(hand) - 1, classify_route(np.stack(hand))  # hand (steps + 1, 3)


def expert_class_name(task: str) -> str:
    """The name of `task`'s expert class in `metaworld.policies` (resolves the name only; imports nothing)."""
    base = task.removesuffix("-v3")
    return EXPERT_CLASS.get(task, "Sawyer" + "".join(w.capitalize() for w in base.split("-")) + "V3Policy")


def make_expert(task: str, routes: bool = True):
    """The scripted expert of `task`: `expert.get_action(obs) -> [4]`. MetaWorld's own (metaworld.policies),
    except for the wall tasks with `routes`: a `RandomRouteExpert`, whose `begin(reset_seed)` picks each
    episode's route. `routes=False` gives MetaWorld's own expert there too (one fixed route; suite mt50)."""
    if task in WALL_TASKS and routes:
        return RandomRouteExpert(task)
    import metaworld.policies as policies

    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    return getattr(policies, expert_class_name(task))()


# The MuJoCo cameras of every MetaWorld v3 Sawyer scene (xyz_base.xml), in model order.
CAMERAS: tuple[str, ...] = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")

# MetaWorld's corner cameras are rolled by 180 degrees about their viewing axis (their image-up axis points
# at the floor), so their images come out upside down. Turning the image by 180 degrees makes them upright
# without mirroring the scene; a vertical flip alone would swap left and right.
UPSIDE_DOWN_CAMERAS: frozenset[str] = frozenset({"corner", "corner2", "corner3", "corner4"})


def camera_names(env) -> list[str]:
    """Names of the MuJoCo cameras of `env`'s model, in model order."""
    return model_camera_names(env.model)


def upright(camera: str, image: np.ndarray) -> np.ndarray:
    """`image` [h,w,3] of `camera` as it should be seen: corner cameras turned by 180 degrees."""
    return image[::-1, ::-1] if camera in UPSIDE_DOWN_CAMERAS else image


# MetaWorld draws each task's goal as a 2 cm sphere (site "goal"; reach red, push green, pick-place blue), 2-3
# pixels wide in a 128 px corner view. Rendered frames draw it with this radius instead, so a policy that sees
# only cameras and proprioception can find the goal in the image; sites have no collision, so nothing else
# changes. Tasks whose goal follows from the scene (door, drawer, window, button, peg) draw no such marker.
GOAL_MARKER_RADIUS = 0.035


def show_goal_marker(env, radius: float = GOAL_MARKER_RADIUS) -> None:
    """Draw `env`'s goal site (if it has one) as a sphere of at least `radius` metres in its frames."""
    import mujoco

    sid = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "goal")
    if sid >= 0:
        env.model.site_size[sid, 0] = max(float(env.model.site_size[sid, 0]), radius)


def make_renderer(env, cameras: list[str], size: int = 128, fast: bool = True) -> CameraRenderer:
    """An offscreen renderer of `cameras` of `env` at `size` x `size` pixels, corner cameras turned upright
    and the goal marker drawn large enough to see (`show_goal_marker`; `dit_policy.envs.render.CameraRenderer`)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    show_goal_marker(env)
    return CameraRenderer(env.model, env.data, cameras, size, fast, UPSIDE_DOWN_CAMERAS, label="MetaWorld")


def render(renderer: CameraRenderer) -> dict[str, np.ndarray]:
    """camera -> upright uint8 [h, w, 3] frame of the renderer's env in its current state."""
    return renderer.render()


class MetaWorldBackend:
    """The evaluation runner's env backend for MetaWorld (`dit_policy.envs.backend`): one env per task,
    reset by seed, success from MetaWorld's own `info["success"]`, states in `layout` (`STATE_LAYOUTS`).
    Holds only the layout name, so it pickles into workers."""

    def __init__(self, layout: str = "full") -> None:
        self.layout = check_layout(layout)

    def make_env(self, task: str):
        return make_env(task)

    def reset(self, env, seed: int) -> np.ndarray:
        return layout_state(self.layout, reset(env, seed))

    def step(self, env, action: np.ndarray) -> tuple[np.ndarray, bool]:
        state, success = step(env, action)
        return layout_state(self.layout, state), success

    def make_renderer(self, env, cameras: list[str], size: int) -> CameraRenderer:
        return make_renderer(env, cameras, size)
