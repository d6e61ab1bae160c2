"""Suite "pusht": Diffusion Policy's PushT (gym-pusht, `dit_policy.envs.pusht_env`), scored as Diffusion Policy
and LeRobot score it. Needs `pip install -e ".[pusht]"` to run; listing and looking it up do not.

One task ("push_t"), 300 steps per episode, reset seeds `pusht_env.episode_seed("eval", seed, i)` (disjoint
from every demo's). Evaluations (one pool of env workers, the same scenes):
  main     the train instruction(s), round-robin  -> success (coverage >= 0.95), Wilson 95% CI
  heldout  the held-out paraphrase                 -> the same, with wording the demos never had
Report extras (`report["pusht"]`): the average over episodes of each episode's maximum coverage (Diffusion
Policy's `max coverage`; an episode ends at success, as in gym-pusht) and of its maximum reward
min(coverage / 0.95, 1) (LeRobot's `avg_max_reward`), for main and held-out; and the routes: which side of
the T the agent first pushed (`pusht_env.classify_route`), their frequencies and normalized entropy over the
successful and the failed main episodes. Each main episode also gets its "max_coverage" and "route".

States: a policy serving "pusht_keypoints" (the generated demos' default) gets the agent's position and the
T's 8 corners; one serving "pusht" (Diffusion Policy's zarr converted with `dit-data convert zarr`) the
5-D agent + block pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dit_policy.envs import pusht_env as pe
from dit_policy.eval.runner import ChunkPolicy, Episode, EpisodeResult
from dit_policy.eval.suites.metaworld import MetaWorldSuite

__all__ = ["INSTRUCTIONS", "PushTSuite", "SUITE"]

INSTRUCTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    pe.TASK: (("push the T into place", "push the T block onto the green target"),
              ("slide the T-shaped piece until it covers the green outline",)),
}


class PushTSuite(MetaWorldSuite):
    """The PushT suite (see the module doc); the evaluation loop is MetaWorldSuite's (main, heldout)."""

    generator = "pusht"
    video_camera = "top"

    def __init__(self, layout: str = pe.DEFAULT_LAYOUT) -> None:
        self.name = "pusht"
        self._tasks = (pe.TASK,)
        self.generate_name = "pusht"
        self.generate_defaults = {}
        self.max_steps = pe.MAX_STEPS
        self.layout = pe.check_layout(layout)
        self.embodiment = pe.embodiment(layout)

    def instructions(self, task: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return INSTRUCTIONS[task]

    def eval_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        return [pe.episode_seed("eval", seed, i) for i in range(episodes)]

    def demo_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        return [pe.episode_seed("train", seed, i) for i in range(episodes)]

    def build_episodes(self, tasks: Sequence[str], episodes_per_task: int, seed: int, kind: str = "main"):
        """Kind "main" (the train instructions, round-robin) or "heldout" (the held-out paraphrase)."""
        if kind not in ("main", "heldout"):
            raise ValueError(f"PushT evaluations are 'main' or 'heldout', got '{kind}'")
        train, heldout = self.instructions(pe.TASK)
        texts = heldout if kind == "heldout" else train
        return [Episode(pe.TASK, s, texts[i % len(texts)])
                for i, s in enumerate(self.eval_seeds(pe.TASK, episodes_per_task, seed))]

    def make_backend(self) -> pe.PushTBackend:
        return pe.PushTBackend(self.layout)

    def expert(self) -> ChunkPolicy:
        from dit_policy.envs.pusht_expert import PushTExpertPolicy

        return PushTExpertPolicy()

    def cameras(self) -> tuple[str, ...]:
        return pe.CAMERAS

    def step_limit(self, tasks: Sequence[str]) -> int:
        return pe.MAX_STEPS

    def policy_embodiment(self, policy: Any) -> dict[str, Any]:
        """The spec of the first state layout (keypoints, pose) `policy` serves, else keypoints."""
        return self.first_served(policy, [pe.embodiment(layout) for layout in ("keypoints", "pose")])

    def evaluate(self, policy: Any, options) -> dict[str, Any]:
        """MetaWorldSuite's evaluation on the state layout of `policy_embodiment(policy)`."""
        spec = self.policy_embodiment(policy)
        if spec["name"] == self.embodiment["name"]:
            return super().evaluate(policy, options)
        return PushTSuite(pe.layout_of(spec["name"])).evaluate(policy, options)

    def keep_states(self, kind: str) -> bool:
        return kind in ("main", "heldout")  # coverage and routes are read off the states

    def report_extras(self, report: dict[str, Any], runs: dict[str, list[EpisodeResult]],
                      tasks: Sequence[str]) -> list[dict[str, Any]]:
        """report["pusht"] (see the module doc); each main episode's max coverage and route."""
        extras: dict[str, Any] = {}
        per_episode: list[dict[str, Any]] = []
        for kind in ("main", "heldout"):
            if kind not in runs:
                continue
            covs = [max_coverage(r.states) for r in runs[kind]]
            extras[kind] = {"avg_max_coverage": float(np.mean(covs)),
                            "avg_max_reward": float(np.mean([min(c / pe.SUCCESS_COVERAGE, 1.0) for c in covs])),
                            "success": float(np.mean([r.success for r in runs[kind]]))}
            if kind == "main":
                routes = [pe.classify_route(r.states) for r in runs[kind]]
                extras["routes"] = route_summary(routes, [r.success for r in runs[kind]])
                per_episode = [{"max_coverage": c, "route": lab} for c, lab in zip(covs, routes)]
        report["pusht"] = extras
        return per_episode


def max_coverage(states: np.ndarray | None) -> float:
    """The largest coverage of the target over a kept state trajectory [T, S]."""
    if states is None:
        raise ValueError("a PushT episode kept no states (run with keep_states=True)")
    return max(pe.coverage(p) for p in pe.poses(states)[1])


def route_summary(routes: Sequence[str], success: Sequence[bool]) -> dict[str, Any]:
    """Route frequencies (over `pusht_env.ROUTE_LABELS`) and normalized entropy, of the successful and the
    failed episodes."""
    def freq(labels: list[str]) -> dict[str, float]:
        return {lab: (labels.count(lab) / len(labels) if labels else 0.0) for lab in pe.ROUTE_LABELS}

    ok = [r for r, s in zip(routes, success) if s]
    failed = [r for r, s in zip(routes, success) if not s]
    return {"labels": list(pe.ROUTE_LABELS), "modes": list(pe.ROUTE_MODES), "frequencies": freq(ok),
            "entropy": pe.route_entropy(ok), "failed_frequencies": freq(failed), "successes": len(ok),
            "failed": len(failed)}


SUITE = PushTSuite()
