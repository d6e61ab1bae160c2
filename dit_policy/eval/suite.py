"""The evaluation-suite interface: what one registered suite provides (see `dit_policy.eval.suites` for the
registry and docs/ARCHITECTURE.md, "How to add a suite").

A suite is one object, `SUITE`, defined in its own module under `dit_policy/eval/suites/`, and named by
one `register_suite(name, module)` line in the registry. It owns everything suite-specific: its tasks and
their train / held-out instructions, the reset seeds (or init-state indices) of its evaluation episodes
and of its demos (disjoint), its step limit, its env backend (built in `dit_policy/envs/`), its embodiment
spec, its scripted expert, and its evaluation with any report extras. Nothing outside the suite's module
and its registry line names it.

Suite modules must be cheap to import (`dit-eval --list-suites` imports all of them): import simulators
inside the methods that need them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from dit_policy.schema import check

if TYPE_CHECKING:
    from dit_policy.envs.backend import EnvBackend
    from dit_policy.eval.runner import ChunkPolicy

__all__ = ["EvalOptions", "Suite"]


PERTURB = "perturb:"  # evaluation kind prefix of a perturbation (`EvalOptions.perturb`)


@dataclass
class EvalOptions:
    """The options of one evaluation, the same for every suite (a suite ignores the ones that do not apply
    to it, or refuses them in `Suite.check_options`). The one evaluation schema: `dit-eval` builds it from its
    flags plus `eval.KEY=VALUE` overrides, a training run's `eval:` section (`config.EvalConfig`) extends it,
    and `suites.evaluate(policy, suite, **options)` takes its fields. Ranges are checked here, once.

    Args:
        episodes_per_task: episodes per task in each evaluation, in [1, 10000].
        seed: evaluation seed in [0, 99); picks the reset seeds / init states.
        out_dir: if given, write report.json, report.md and success.png there (a training run's: its
            eval/ folder when unset).
        workers: env worker processes.
        heldout: also evaluate with held-out paraphrases.
        swap: also run the instruction-swap check (suites that have one).
        chains: also run the suite's instruction chains (suites that have them).
        calvin_chains: also run this many CALVIN-protocol chains (`dit_policy.eval.chains`; suites with
            `has_calvin_chains`), in [0, 1000000]; 0 runs none.
        tasks: a subset of the suite's tasks (None: all), non-empty and without repeats.
        progress: show tqdm progress bars.
        checkpoint: checkpoint path or name recorded in the report (a training run's: its final checkpoint).
        max_concurrent: the most episodes in flight at once (None: the suite's default).
        max_steps: env step limit per episode (per subtask for chains); None: the suite's `max_steps`.
        videos: record the first `videos` main episodes of each task as mp4 in out_dir/videos/ (needs out_dir),
            in [0, episodes_per_task].
        video_camera: camera of the videos (None: the policy's first camera, else the suite's default).
        video_size: video frame size in pixels (None: the policy's image size, else the suite's default).
        video_fps: frame rate of the videos.
        failure_videos: also record a video of the first failed main episode of each task (MetaWorld-style
            suites: the episode is run again, recorded; each video is named with the replay's own outcome).
        perturb: also evaluate these perturbations of the suite (`Suite.perturbations`, e.g. LIBERO-PRO's
            "lan", "swap", "with_mug"), each on the same init states, as evaluation kind PERTURB + name.
    """

    episodes_per_task: int = 10
    seed: int = 0
    out_dir: str | None = None
    workers: int = 2
    heldout: bool = True
    swap: bool = True
    chains: bool = True
    calvin_chains: int = 0
    tasks: list[str] | None = None
    progress: bool = True
    checkpoint: str | None = None
    max_concurrent: int | None = None
    max_steps: int | None = None
    videos: int = 0
    video_camera: str | None = None
    video_size: int | None = None
    video_fps: int = 30
    perturb: list[str] = field(default_factory=list)
    failure_videos: bool = False

    def __post_init__(self) -> None:
        if self.out_dir is not None:
            self.out_dir = os.fspath(self.out_dir)
        e = self.episodes_per_task
        check(1 <= e <= 10_000, "eval.episodes_per_task", f"must be in [1, 10000] (got {e})")
        check(0 <= self.seed < 99, "eval.seed", f"must be in [0, 99) (got {self.seed})")
        check(self.workers >= 1, "eval.workers", f"must be >= 1 (got {self.workers})")
        check(0 <= self.calvin_chains <= 1_000_000, "eval.calvin_chains",
              f"must be in [0, 1000000] (got {self.calvin_chains})")
        for key in ("max_concurrent", "max_steps", "video_size"):
            value = getattr(self, key)
            check(value is None or value >= 1, f"eval.{key}", f"must be >= 1, or null (got {value})")
        check(self.video_fps >= 1, "eval.video_fps", f"must be >= 1 (got {self.video_fps})")
        check(0 <= self.videos <= e, "eval.videos", f"must be in [0, episodes_per_task={e}] (got {self.videos})")
        if self.tasks is not None:
            tasks = list(self.tasks)
            check(bool(tasks) and len(set(tasks)) == len(tasks), "eval.tasks",
                  f"must be a non-empty list without repeats, or null for all (got {tasks})")
        perturb = list(self.perturb)
        check(len(set(perturb)) == len(perturb), "eval.perturb", f"names a perturbation twice (got {perturb})")


class Suite:
    """One language-conditioned evaluation suite. Subclasses set the class attributes (or instance ones in
    `__init__`) and implement the methods that raise NotImplementedError.

    Attributes:
        name: the registry name, e.g. "metaworld-mt10".
        embodiment: the embodiment spec of the suite's robot (name, state/action dims and names, cameras, fps,
            action space), the one its demos are written with; `embodiment["name"]` selects the robot of a
            multi-robot policy.
        max_steps: the default env step limit of one episode (of one goal, for chains).
        generator: the `dit-data generate` source that writes this suite's demos (a name in
            `dit_policy.data.generators.GENERATORS`, or a generator module's dotted path), or None for none.
        generate_defaults: the generator options this suite fixes (e.g. its task list), as argparse dests.
        default_max_concurrent: episodes in flight when the caller sets none (None: all of one evaluation).
        has_calvin_chains: whether the suite runs CALVIN-protocol chains (`EvalOptions.calvin_chains`).
    """

    name: str = ""
    embodiment: Mapping[str, Any] = {}
    max_steps: int = 0
    generator: str | None = None
    generate_defaults: Mapping[str, Any] = {}
    default_max_concurrent: int | None = None
    has_calvin_chains: bool = False

    # --- what the suite is -------------------------------------------------------------------------

    def tasks(self) -> tuple[str, ...]:
        """All tasks of the suite, in report order."""
        raise NotImplementedError

    def instructions(self, task: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(train paraphrases, held-out paraphrases) of `task`; held-out ones never appear in demos."""
        raise NotImplementedError

    def eval_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        """Reset seeds (or init-state indices) of the first `episodes` main evaluation episodes of `task`
        under evaluation seed `seed`: what `Episode.seed` gets."""
        raise NotImplementedError

    def demo_seeds(self, task: str, episodes: int, seed: int = 0) -> list[int]:
        """Reset seeds the suite's demo generator uses for the first `episodes` demo attempts of `task`
        under dataset seed `seed`; disjoint from every `eval_seeds`."""
        raise NotImplementedError

    def make_backend(self) -> EnvBackend:
        """A new (picklable) env backend object for the runner's env workers (`dit_policy.envs.backend`)."""
        raise NotImplementedError

    def expert(self) -> ChunkPolicy:
        """The suite's scripted expert behind the policy interface (`dit-eval --policy expert`): its ceiling."""
        raise NotImplementedError

    # --- how it is evaluated -----------------------------------------------------------------------

    def check_options(self, options: EvalOptions) -> None:
        """ValueError naming an option this suite cannot honour (called before anything runs; the option's own
        range was checked when it was built)."""
        if options.videos and options.out_dir is None:
            raise ValueError("videos > 0 needs out_dir (the videos are written to out_dir/videos/)")
        if options.failure_videos and options.out_dir is None:
            raise ValueError("failure_videos needs out_dir (the videos are written to out_dir/videos/failures/)")
        if options.calvin_chains and not self.has_calvin_chains:
            raise ValueError(f"suite '{self.name}' has no CALVIN-protocol chains (calvin_chains must be 0)")
        if options.video_camera is not None and options.video_camera not in self.cameras():
            raise ValueError(f"unknown video_camera '{options.video_camera}', expected one of {list(self.cameras())}")
        if options.perturb:
            known = self.perturbations()
            unknown = [p for p in options.perturb if p not in known]
            if unknown:
                raise ValueError(f"unknown perturbation(s) {unknown} of suite '{self.name}', expected some of "
                                 f"{list(known)}")

    def evaluation_phrasings(self) -> set[str]:
        """Every instruction an evaluation gives that no demo does: the held-out paraphrases of every task (and
        a suite's perturbed instructions); training-time rephrasing never produces one (`data.rephrase`)."""
        return {text for task in self.tasks() for text in self.instructions(task)[1]}

    def perturbations(self) -> tuple[str, ...]:
        """The perturbed variants of this suite `EvalOptions.perturb` may name (none by default)."""
        return ()

    def policy_embodiment(self, policy: ChunkPolicy) -> Mapping[str, Any]:
        """The embodiment spec `policy` is evaluated with (a suite whose envs offer several state layouts picks
        the one the policy serves: `first_served`); default: `embodiment`."""
        return self.embodiment

    def first_served(self, policy: Any, specs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        """The first of `specs` (one per state layout) whose name `policy` serves, else `embodiment`."""
        names = getattr(policy, "embodiment_names", None) or [getattr(policy, "embodiment", {}).get("name")]
        return dict(next((s for s in specs if s["name"] in names), self.embodiment))

    def cameras(self) -> tuple[str, ...]:
        """The cameras the suite's envs can render (for `--video-camera` and a policy's cameras)."""
        return ()

    def evaluate(self, policy: ChunkPolicy, options: EvalOptions) -> dict[str, Any]:
        """Run the evaluation and return (and write to `options.out_dir`) the report: at least the fields of
        `dit_policy.eval.metrics.base_report`, plus "wall_s", "videos", "episodes" and the suite's extras."""
        raise NotImplementedError

    # --- shared behaviour --------------------------------------------------------------------------

    def resolve_tasks(self, tasks: Sequence[str] | None = None) -> tuple[str, ...]:
        """The suite's tasks, or the given subset of them (in the given order). ValueError names a bad value."""
        all_tasks = self.tasks()
        if tasks is None:
            return all_tasks
        tasks = tuple(tasks)
        unknown = [t for t in tasks if t not in all_tasks]
        if unknown:
            raise ValueError(
                f"unknown task(s) {unknown} for suite '{self.name}', expected some of {list(all_tasks)}"
            )
        if not tasks or len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks must be a non-empty list without repeats, got {list(tasks)}")
        return tasks

    def describe(self) -> dict[str, Any]:
        """One line of `dit-eval --list-suites`: name, number of tasks, step limit and embodiment name."""
        return {
            "name": self.name,
            "tasks": len(self.tasks()),
            "max_steps": self.max_steps,
            "embodiment": self.embodiment.get("name", ""),
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"
