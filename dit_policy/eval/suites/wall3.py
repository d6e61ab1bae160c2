"""Suite "metaworld-wall3": the multimodal MetaWorld wall tasks (`dit_policy.envs.metaworld_wall`), whose
experts pass the wall by one of two routes. On top of the MetaWorld report it gives which route around the
wall each main rollout took (`dit_policy.eval.routes`: frequencies and entropy of the successful ones,
routes of the failed ones) in `report["modes"]` and each main episode's "route"."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from dit_policy.envs.metaworld_wall import WALL_TASKS
from dit_policy.eval.runner import ChunkPolicy, EpisodeResult
from dit_policy.eval.suites.metaworld import MetaWorldSuite


class WallSuite(MetaWorldSuite):
    """MetaWorldSuite + the routes of the main rollouts (their states are kept to classify them)."""

    def expert(self) -> ChunkPolicy:
        from dit_policy.eval.expert import MultimodalExpertPolicy

        return MultimodalExpertPolicy()

    def keep_states(self, kind: str) -> bool:
        return kind == "main"

    def report_extras(self, report: dict[str, Any], runs: dict[str, list[EpisodeResult]],
                      tasks: Sequence[str]) -> list[dict[str, Any]]:
        from dit_policy.eval.routes import route_labels, route_report

        labels = route_labels(runs["main"])
        report["modes"] = route_report(tasks, runs["main"], labels)
        return [{"route": label} for label in labels]  # the main episodes come first, in order


SUITE = WallSuite("metaworld-wall3", WALL_TASKS, generate_name="wall3")
