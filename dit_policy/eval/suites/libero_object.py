"""Suite "libero-object": LIBERO's libero_object benchmark (Panda, robosuite 1.4), evaluated as LIBERO and openpi
do: LIBERO's init states (the first N of 50 per task), LIBERO's instructions, LIBERO's success check, 280 steps
after 10 settle steps (`dit_policy.envs.libero_env`). Needs `pip install -e ".[libero]"` to run; listing and
looking it up do not.

Evaluations (one pool of env workers, the same init states):
  main     task A's init states 0..N-1, LIBERO's instruction of A          -> per-task success, Wilson 95% CI
  heldout  the same scenes, A's held-out paraphrases (written here, round-robin)
  swap     task A's scene, task B's instruction (B = next task)             -> how often A is done anyway
  perturb  with `--perturb lan,swap,...`: LIBERO-PRO's variants of each task (`dit_policy.envs.libero_pro`:
           rephrased, other objects, swapped positions, a new task, a distractor), init states 0..N-1 of each
           -> success per perturbation and its ratio to the unperturbed main evaluation
Demos (`dit-data generate libero-object`) start from fresh layouts of LIBERO's placement sampler (`demo_seed`,
>= TRAIN_SEED_BASE), never from one of the 50 init states the evaluations use.

States: the suite's embodiment is "panda_libero" (8-D proprio, the spec `dit-data convert hdf5` gives LIBERO's
own datasets and `dit-data generate` writes by default). A policy that serves "panda_libero_scene" (demos made
with `--state scene`) gets every object and fixture of the scene in a task-independent order instead, and one
that serves "panda_libero_privileged" (`--state privileged`, comparison only) the task's goal objects. The
expert (`LiberoExpertPolicy`, `dit-eval --policy expert`) is `libero_expert.EXPERTS[suite]` on "scene"
states, told its task by the instruction.
"""

from __future__ import annotations

import copy
import weakref
from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import libero_env as le
from dit_policy.envs import libero_pro as lp
from dit_policy.envs.libero_goal_expert import GOAL_SUITES
from dit_policy.eval.metrics import perturbation_report
from dit_policy.eval.runner import Episode
from dit_policy.eval.suite import PERTURB
from dit_policy.eval.suites.metaworld import MetaWorldSuite

__all__ = ["LIBERO_OBJECT_TASKS", "LiberoExpertPolicy", "LiberoSuite"]

_PICK = "pick_up_the_{}_and_place_it_in_the_basket"
# task -> (LIBERO's instruction, held-out paraphrases written for this suite; never in the demos)
_OBJECTS: dict[str, tuple[str, str]] = {
    "alphabet_soup": ("put the alphabet soup can into the basket", "grab the can of alphabet soup and drop it in the basket"),
    "cream_cheese": ("move the cream cheese box into the basket", "take the cream cheese and put it inside the basket"),
    "salad_dressing": ("put the bottle of salad dressing in the basket", "lift the salad dressing and set it in the basket"),
    "bbq_sauce": ("place the barbecue sauce bottle in the basket", "grab the bbq sauce and drop it into the basket"),
    "ketchup": ("put the ketchup bottle into the basket", "take the ketchup and place it inside the basket"),
    "tomato_sauce": ("move the can of tomato sauce into the basket", "lift the tomato sauce and put it in the basket"),
    "butter": ("put the butter box in the basket", "grab the butter and set it inside the basket"),
    "milk": ("place the milk carton into the basket", "take the milk and drop it in the basket"),
    "chocolate_pudding": ("put the chocolate pudding box in the basket", "move the chocolate pudding into the basket"),
    "orange_juice": ("place the orange juice carton in the basket", "grab the orange juice and put it into the basket"),
}
LIBERO_OBJECT_TASKS: tuple[str, ...] = tuple(_PICK.format(o) for o in _OBJECTS)  # LIBERO's order
INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    _PICK.format(o): ((f"pick up the {o.replace('_', ' ')} and place it in the basket",), heldout)
    for o, heldout in _OBJECTS.items()
}


class LiberoSuite(MetaWorldSuite):
    """A LIBERO suite (see the module doc); the evaluation loop is MetaWorldSuite's (main, heldout, swap).

    Args:
        name: the registry name, a key of `libero_env.SUITES`.
        tasks: LIBERO task names in LIBERO's order.
        instructions: task -> (train: LIBERO's instruction, held-out paraphrases).
    """

    generator = "libero"
    video_camera = "agentview"  # videos of state-only policies
    default_max_concurrent = 4  # episodes in flight: each env holds ~1 GB in its worker

    def __init__(self, name: str, tasks: Sequence[str],
                 instructions: dict[str, tuple[tuple[str, ...], tuple[str, ...]]]) -> None:
        self.name = le.check_suite(name)
        self._tasks = tuple(tasks)
        self._instructions = instructions
        self.generate_name = name
        self.generate_defaults = {"suite": name}
        self.max_steps = le.MAX_STEPS[name]
        self.embodiment = le.embodiment("proprio")
        self.layout = "proprio"

    def instructions(self, task: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return self._instructions[task]

    def eval_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        """LIBERO's init states 0..episodes-1 (the protocol fixes them: `seed` picks nothing)."""
        if not 1 <= episodes <= le.NUM_INIT_STATES:
            raise ValueError(f"LIBERO has {le.NUM_INIT_STATES} init states per task, asked for {episodes} episodes")
        return list(range(episodes))

    def demo_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        k = self._tasks.index(task)
        return [le.demo_seed(seed, k, i) for i in range(episodes)]

    def make_backend(self) -> le.LiberoBackend:
        return le.LiberoBackend(self.name, layout=self.layout)

    def expert(self) -> LiberoExpertPolicy:
        return LiberoExpertPolicy(self)

    def cameras(self) -> tuple[str, ...]:
        return le.CAMERAS

    def step_limit(self, tasks: Sequence[str]) -> int:
        return le.MAX_STEPS[self.name]

    def perturbations(self) -> tuple[str, ...]:
        """LIBERO-PRO's installed variants of this suite (`libero_pro.variants`); () without the libero extra."""
        try:
            return lp.variants(le.SUITES[self.name])
        except ImportError:
            return ()

    def evaluation_phrasings(self) -> set[str]:
        """The held-out paraphrases and LIBERO-PRO's instructions (those of its lan and task variants)."""
        canonical = {text for task in self._tasks for text in self.instructions(task)[0]}
        perturbed = {v.instruction for p in self.perturbations()
                     for v in lp.variant_tasks(le.SUITES[self.name], p).values()}
        return super().evaluation_phrasings() | (perturbed - canonical)

    def check_options(self, options) -> None:
        if options.perturb and not self.perturbations():
            raise ValueError(f"perturbations of '{self.name}' need LIBERO-PRO: pip install -e \".[libero]\"")
        super().check_options(options)
        self.eval_seeds(self._tasks[0], options.episodes_per_task)
        for p in options.perturb:
            for task in self.resolve_tasks(options.tasks):
                have = lp.variant_tasks(le.SUITES[self.name], p)[task].init_states
                if options.episodes_per_task > have:
                    raise ValueError(f"LIBERO-PRO '{p}' has {have} init states for task '{task}', asked for "
                                     f"{options.episodes_per_task} episodes per task")

    def policy_embodiment(self, policy: Any) -> dict[str, Any]:
        """The spec of the first state layout (proprio, scene, privileged) that `policy` serves, else proprio."""
        return self.first_served(policy, [le.embodiment(layout) for layout in le.STATE_LAYOUTS])

    def evaluate(self, policy: Any, options) -> dict[str, Any]:
        """MetaWorldSuite's evaluation on the state layout of `policy_embodiment(policy)`."""
        spec = self.policy_embodiment(policy)
        if spec["name"] == self.embodiment["name"]:
            return super().evaluate(policy, options)
        view = copy.copy(self)
        view.embodiment, view.layout = spec, le.layout_of(spec["name"])
        return MetaWorldSuite.evaluate(view, policy, options)

    def keep_states(self, kind: str) -> bool:
        """Scene states carry every object's pose: kept for the failure analysis (`report_extras`)."""
        return self.layout == "scene" and kind in ("main", "heldout")

    def report_extras(self, report: dict[str, Any], runs: dict, tasks: Sequence[str]) -> list[dict[str, Any]]:
        """With scene states: report["failures"] (the main evaluation's failed episodes by class, per task;
        `dit_policy.eval.failures`; "failures_heldout" the same for the paraphrases) and each main episode's
        class."""
        perturbed = {k[len(PERTURB):]: r for k, r in runs.items() if k.startswith(PERTURB)}
        if perturbed:
            report["perturbations"] = perturbation_report(report, perturbed, tasks)
        if self.layout != "scene":
            return []
        from dit_policy.eval.failures import failure_report

        objects = {t: (le.goal_predicates(self.name, t) if self.name in GOAL_SUITES
                       else tuple(le.goal_objects(self.name, t)[:2])) for t in tasks}
        report["failures"], labels = failure_report(runs["main"], tasks, objects)
        if "heldout" in runs:
            report["failures_heldout"] = failure_report(runs["heldout"], tasks, objects)[0]
        return [{"failure": label} for label in labels]

    def build_episodes(self, tasks: Sequence[str], episodes_per_task: int, seed: int, kind: str = "main"):
        """Kinds main, heldout and swap (the module doc), or PERTURB + a LIBERO-PRO variant: each task's variant
        (its scene, init states and instruction; `Episode.task` is the base task it perturbs)."""
        if kind.startswith(PERTURB):
            variant = kind[len(PERTURB):]
            perturbed = lp.variant_tasks(le.SUITES[self.name], variant)
            return [Episode(t, s, perturbed[t].instruction, lp.task_key(variant, perturbed[t].task))
                    for t in tasks for s in self.eval_seeds(t, episodes_per_task, seed)]
        episodes = []
        for k, scene in enumerate(tasks):
            asked = tasks[(k + 1) % len(tasks)] if kind == "swap" else scene
            train, heldout = self.instructions(asked)
            texts = heldout if kind == "heldout" else train
            for i, s in enumerate(self.eval_seeds(scene, episodes_per_task, seed)):
                episodes.append(Episode(asked, s, texts[i % len(texts)], scene))
        return episodes


class LiberoExpertPolicy:
    """A LIBERO suite's expert (`libero_expert.EXPERTS`) behind the policy interface (To = H = Ta = 1), from "scene" states.

    Maps each instruction (train or held-out) to its task, and the task to its object and basket (LIBERO's
    `obj_of_interest`: an expert knows its task); the object's shape (`libero_expert.object_points`) comes from
    one private env per task, built on first use. An episode's waypoint state lives with the
    episode's generator (the runner passes one per episode), so episodes may share a batch in any order.
    """

    obs_horizon: int = 1
    action_horizon: int = 1
    action_exec: int = 1

    def __init__(self, suite: LiberoSuite) -> None:
        self.suite = suite
        self.embodiment = le.embodiment("scene")
        self.embodiment_names = [self.embodiment["name"]]
        self._task_of = {t: task for task in suite.tasks() for split in suite.instructions(task) for t in split}
        self._points: dict[str, tuple] = {}  # task -> (object points, receptacle points, [obj, receptacle]),
        # or for libero-goal / libero-10 (goal predicates, libero_goal_expert.Geometry)
        self._experts: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def _perturbed_instructions(self) -> dict[str, str]:
        """LIBERO-PRO's instructions -> the base task whose goal they ask for (those with one)."""
        bench = le.SUITES[self.suite.name]
        return {v.instruction: v.asks for p in self.suite.perturbations()
                for v in lp.variant_tasks(bench, p).values() if v.asks is not None}

    def _task_objects(self, task: str) -> tuple:
        if task not in self._points:
            from dit_policy.envs import libero_expert as lx
            from dit_policy.envs import libero_goal_expert as gx

            lenv = le.make_env(self.suite.name, task)
            le.reset(lenv, 0)
            if self.suite.name in GOAL_SUITES:  # (goal predicates, Geometry)
                gx.check_scripted(self.suite.name, [task])
                goal = gx.task_goal(lenv)
                self._points[task] = goal, gx.geometry_of(lenv, goal)
            else:
                names = lenv.objects_of_interest
                self._points[task] = lx.object_points(lenv, names[0]), lx.object_points(lenv, names[1]), names
            lenv.env.close()
        return self._points[task]

    def predict_action_chunk(self, obs: dict[str, Any], instruction: list[str], generator: Any = None):
        """obs["state"] [B, To, 264] -> actions [B, 1, 7]; `generator`: one per episode (its expert's key)."""
        import torch

        from dit_policy.envs import libero_expert as lx
        from dit_policy.envs import libero_goal_expert as gx

        state = obs["state"][:, -1].detach().cpu().numpy()  # (B, 264)
        if generator is None or len(generator) != len(instruction) or state.shape[0] != len(instruction):
            raise ValueError("LiberoExpertPolicy needs one generator per episode and [B, To, S] states")
        out = np.zeros((len(instruction), 7), np.float32)  # (B, 7)
        for b, text in enumerate(instruction):
            if text not in self._task_of:
                self._task_of.update(self._perturbed_instructions())
            if text not in self._task_of:
                raise ValueError(f"LiberoExpertPolicy does not know the instruction '{text}'")
            task = self._task_of[text]
            if self.suite.name in GOAL_SUITES:
                goal, geo = self._task_objects(task)
                expert = self._experts.setdefault(generator[b], gx.GoalExpert(gx.plan_of(goal, geo), geo))
                out[b] = expert.act(gx.scene_of(state[b]))
                continue
            expert = self._experts.setdefault(generator[b], lx.EXPERTS[self.suite.name]())
            points, target_points, (obj, basket) = self._task_objects(task)
            out[b] = expert.act(lx.view_of_state(state[b], points, obj, basket, target_points))
        return torch.from_numpy(out)[:, None]  # (B, 1, 7)


SUITE = LiberoSuite("libero-object", LIBERO_OBJECT_TASKS, INSTRUCTIONS)
