"""The scripted MetaWorld experts behind the policy interface: the suite's oracle and the harness's test policy.

`ExpertPolicy` reads each instruction, maps it back to its task through `INSTRUCTIONS` (train and
held-out paraphrases), and calls that task's scripted expert on the latest state. It therefore follows
the instruction, not the scene: under the instruction-swap check it runs task B's expert in task A's
scene.

With `single_route_walls=True` (suite metaworld-mt50) it runs MetaWorld's own experts on the wall tasks too
(one fixed route each); by default it refuses them.

`MultimodalExpertPolicy` adds the wall tasks' experts (`metaworld_wall`), which take one of two routes per
episode: the route is drawn from the episode's own generator (the runner passes one per episode, seeded from
the episode), once, on the episode's first step, and kept for the generator's lifetime.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from dit_policy.envs.metaworld_env import EMBODIMENT, INSTRUCTIONS, make_expert
from dit_policy.envs.metaworld_wall import MODES, WALL_TASKS, WallExpert


def instruction_to_task(tasks: Sequence[str] | None = None) -> dict[str, str]:
    """Every paraphrase (train and held-out) of `tasks` (default: all) -> its task."""
    out: dict[str, str] = {}
    for task in tasks if tasks is not None else INSTRUCTIONS:
        train, heldout = INSTRUCTIONS[task]
        for text in (*train, *heldout):
            if out.setdefault(text, task) != task:
                raise ValueError(f"instruction '{text}' belongs to both '{out[text]}' and '{task}'")
    return out


class ExpertPolicy:
    """Scripted-expert policy with the `predict_action_chunk` interface (To = H = Ta = 1).

    Args:
        tasks: tasks whose instructions it understands (default: every task in INSTRUCTIONS).
        single_route_walls: run MetaWorld's own expert on the wall tasks (its one fixed route, as suite
            metaworld-mt50 does); False refuses them (wall3's experts take two routes: MultimodalExpertPolicy).
    """

    obs_horizon: int = 1
    action_horizon: int = 1
    action_exec: int = 1

    def __init__(self, tasks: Sequence[str] | None = None, single_route_walls: bool = False) -> None:
        self._task_of = instruction_to_task(tasks)
        self._single_route_walls = single_route_walls
        self._experts: dict[str, Any] = {}  # task -> metaworld.policies expert, built on first use
        self.action_dim = int(EMBODIMENT["action_dim"])
        self.embodiment_names = [EMBODIMENT["name"]]

    def task_of(self, instruction: str) -> str:
        """The task an instruction names; ValueError for an instruction it does not know."""
        try:
            return self._task_of[instruction]
        except KeyError:
            raise ValueError(f"ExpertPolicy does not know the instruction '{instruction}'") from None

    def predict_action_chunk(self, obs: dict[str, torch.Tensor], instruction: list[str]) -> torch.Tensor:
        """obs["state"] [B, To, S] -> actions [B, 1, A] from each instruction's expert on the last state."""
        return self._predict(obs, instruction, None)

    def _expert(self, task: str, generator: torch.Generator | None) -> Any:
        if task in WALL_TASKS and not self._single_route_walls:
            raise ValueError(f"'{task}' has a multimodal expert (a route per episode): "
                             "use MultimodalExpertPolicy")
        if task not in self._experts:
            self._experts[task] = make_expert(task, routes=False)
        return self._experts[task]

    def _predict(
        self,
        obs: dict[str, torch.Tensor],
        instruction: list[str],
        generator: Sequence[torch.Generator] | None,
    ) -> torch.Tensor:
        state = obs["state"]
        if state.ndim != 3 or state.shape[0] != len(instruction):
            raise ValueError(
                f"obs['state'] must be [B, To, S] with B = len(instruction) = {len(instruction)}, "
                f"got {tuple(state.shape)}"
            )
        last = state[:, -1].detach().cpu().numpy().astype(np.float64)  # (B, S)
        actions = np.zeros((len(instruction), self.action_dim), np.float32)  # (B, A)
        if generator is not None and len(generator) != len(instruction):
            raise ValueError(f"{len(generator)} generators for {len(instruction)} instructions")
        for b, text in enumerate(instruction):
            expert = self._expert(self.task_of(text), None if generator is None else generator[b])
            actions[b] = expert.get_action(last[b])
        return torch.from_numpy(actions)[:, None]  # (B, 1, A)


class MultimodalExpertPolicy(ExpertPolicy):
    """`ExpertPolicy` that also runs the wall tasks' two-route experts, one random route per episode.

    The episode is known by its generator (`generator=`, one per batch row, as the runner passes them): the
    first call that sees a generator draws the episode's route from it (a fair coin over `MODES`), later
    calls with the same generator keep that route. Other tasks' experts ignore the generators.
    """

    def __init__(self, tasks: Sequence[str] | None = None) -> None:
        super().__init__(tasks)
        # generator -> (task, its route's expert); weak keys: an episode's entry goes with its generator
        self._routes: weakref.WeakKeyDictionary[torch.Generator, tuple[str, WallExpert]] = (
            weakref.WeakKeyDictionary()
        )

    def predict_action_chunk(
        self,
        obs: dict[str, torch.Tensor],
        instruction: list[str],
        generator: Sequence[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """As `ExpertPolicy.predict_action_chunk`; `generator` (one per row) is needed by the wall tasks."""
        return self._predict(obs, instruction, generator)

    def route_of(self, generator: torch.Generator) -> str | None:
        """The route the episode of `generator` takes (None: it has not started, or is not a wall task)."""
        entry = self._routes.get(generator)
        return entry[1].mode if entry is not None else None

    def _expert(self, task: str, generator: torch.Generator | None) -> Any:
        if task not in WALL_TASKS:
            return super()._expert(task, generator)
        if generator is None:
            raise ValueError(f"MultimodalExpertPolicy needs generator= (one per episode) for '{task}'")
        entry = self._routes.get(generator)
        if entry is None or entry[0] != task:
            mode = MODES[int(torch.randint(len(MODES), (1,), generator=generator))]
            entry = self._routes[generator] = (task, WallExpert(task, mode))
        return entry[1]
