"""Suite "metaworld-mt50": MetaWorld's 50 MT50 tasks (Sawyer; `dit_policy.envs.metaworld_mt50`), per-task
success, held-out paraphrases and the instruction-swap check (`dit_policy.eval.suites.metaworld`).

Its scripted experts are MetaWorld's own on every task, the three wall tasks' single fixed route included
(wall3 runs two-route ones there), in demo generation and as `dit-eval --policy expert`; they reach 0.98
(10 episodes per task, eval seed 0). The step limit is its tasks' longest, 300 (the wall tasks'). An
evaluation runs 100 episodes at a time by default: each in-flight episode holds its own env (~23 MB).
"""

from __future__ import annotations

from dit_policy.envs.metaworld_mt50 import MT50_TASKS
from dit_policy.eval.runner import ChunkPolicy
from dit_policy.eval.suites.metaworld import MetaWorldSuite


class MT50Suite(MetaWorldSuite):
    """MetaWorldSuite with MetaWorld's own experts on the wall tasks and 100 episodes in flight."""

    route_experts = False
    default_max_concurrent = 100

    def expert(self) -> ChunkPolicy:
        from dit_policy.eval.expert import ExpertPolicy

        return ExpertPolicy(single_route_walls=True)


SUITE = MT50Suite("metaworld-mt50", MT50_TASKS, generate_name="mt50")
