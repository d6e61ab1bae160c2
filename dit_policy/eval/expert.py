"""The scripted MetaWorld experts behind the policy interface: the suite's oracle and the harness's test policy.

`ExpertPolicy` reads each instruction, maps it back to its task through `INSTRUCTIONS` (train and
held-out paraphrases), and calls that task's scripted expert on the latest state. It therefore follows
the instruction, not the scene: under the instruction-swap check it runs task B's expert in task A's
scene.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from dit_policy.envs.metaworld_env import EMBODIMENT, INSTRUCTIONS, make_expert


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
    """

    obs_horizon: int = 1
    action_horizon: int = 1
    action_exec: int = 1

    def __init__(self, tasks: Sequence[str] | None = None) -> None:
        self._task_of = instruction_to_task(tasks)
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
        state = obs["state"]
        if state.ndim != 3 or state.shape[0] != len(instruction):
            raise ValueError(
                f"obs['state'] must be [B, To, S] with B = len(instruction) = {len(instruction)}, "
                f"got {tuple(state.shape)}"
            )
        last = state[:, -1].detach().cpu().numpy().astype(np.float64)  # (B, S)
        actions = np.zeros((len(instruction), self.action_dim), np.float32)  # (B, A)
        for b, text in enumerate(instruction):
            task = self.task_of(text)
            if task not in self._experts:
                self._experts[task] = make_expert(task)
            actions[b] = self._experts[task].get_action(last[b])
        return torch.from_numpy(actions)[:, None]  # (B, 1, A)
