"""Suite "metaworld-mt10": MetaWorld's MT10 tasks (Sawyer), per-task success, held-out paraphrases and the
instruction-swap check (`dit_policy.eval.suites.metaworld`); the scripted experts reach ~0.98."""

from __future__ import annotations

from dit_policy.envs.metaworld_env import MT10_TASKS
from dit_policy.eval.suites.metaworld import MetaWorldSuite

SUITE = MetaWorldSuite("metaworld-mt10", MT10_TASKS, generate_name="mt10")
