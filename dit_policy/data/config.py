"""The data section of a training config: the stream (`DataConfig`), its mixture (`SourceConfig`), the
per-camera augmentation (`AugmentConfig`) and the demo generation of the default job (`GenerateConfig`).

dit_policy/config.py composes them into `Config`; nothing here imports it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from dit_policy.data.generators import GENERATORS, generator_options
from dit_policy.schema import check

__all__ = ["NORM_MODES", "AugmentConfig", "DataConfig", "GenerateConfig", "SourceConfig"]

NORM_MODES = ("mean_std", "min_max", "quantile", "identity")


@dataclass
class GenerateConfig:
    """How the default job generates demonstrations when `data.root` has none.

    Args:
        enabled: generate demos into `data.root` if it holds no manifest.json.
        source: a demo generator (`dit-data generate --help` lists them): metaworld (scripted experts per
            task), ogbench (scene-v0 chains of oracle subtasks), libero (LIBERO experts; needs the libero
            extra), pusht (push planner; needs the pusht extra).
        suite: the suite whose demos to generate (metaworld: a registered suite or its short name, e.g. mt10;
            libero: a LIBERO suite; null = the source's default); `dit_policy.eval.suites`.
        episodes_per_task: successful expert episodes per task (metaworld, libero).
        episodes: episodes to write (ogbench: play episodes, chains of subtasks; pusht: demos).
        workers: parallel generator processes.
        seed: generation seed (reset seeds are disjoint from evaluation's).
        tasks: a subset of the suite's tasks (null = all).
        cameras: cameras to render into the demos (empty = state only), e.g. [corner2, gripperPOV] (metaworld)
            or [front] (ogbench).
        image_size: rendered square image side.
        codec: frame codec of the cameras (h264 | jpeg | png).
        options: the source's own options, defined, checked and defaulted by its generator module's `Options`
            dataclass (e.g. `data_tools.ogbench_gen.Options`: state_layout, oracle, action_noise,
            subtasks_per_episode); the ones not given take its defaults. `dit-data generate SOURCE --help`
            shows the same options as flags, with their defaults.
    """

    enabled: bool = False
    source: str = "metaworld"
    suite: str | None = None
    episodes_per_task: int = 50
    workers: int = 2
    seed: int = 0
    tasks: list[str] | None = None
    cameras: list[str] = field(default_factory=list)
    image_size: int = 128
    codec: str = "h264"
    episodes: int = 100
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check(self.source in GENERATORS, "data.generate.source", f"must be one of {GENERATORS.names()}")
        check(self.episodes >= 1, "data.generate.episodes", "must be >= 1")
        check(self.episodes_per_task >= 1, "data.generate.episodes_per_task", "must be >= 1")
        check(self.workers >= 1, "data.generate.workers", "must be >= 1")
        generator_options(self.source, self.options)  # checked here, built again by the generator


@dataclass
class AugmentConfig:
    """Training-only image augmentation of one camera (never applied in evaluation).

    Args:
        enabled: augment this camera.
        crop_scale: min area fraction of the random crop, resized back to full size (1 = no crop).
        brightness, contrast, saturation, hue: colour-jitter strengths (0 = off).
    """

    enabled: bool = True
    crop_scale: float = 0.85
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.02

    def __post_init__(self) -> None:
        check(0.1 <= self.crop_scale <= 1.0, "data.augment.crop_scale", "must be in [0.1, 1]")
        check(0.0 <= self.hue <= 0.5, "data.augment.hue", "must be in [0, 0.5]")


@dataclass
class SourceConfig:
    """One dataset of a mixture.

    Args:
        path: dataset directory (manifest.json + shards).
        weight: relative sampling weight.
    """

    path: str = ""
    weight: float = 1.0


@dataclass
class DataConfig:
    """The training data stream.

    Args:
        root: dataset directory holding manifest.json and WebDataset shards, or a URL of one (http(s)://,
            s3://, gs://, pipe:CMD; `dit_policy.data.remote`), as is every `sources[*].path`.
        num_workers: DataLoader worker processes (0 decodes in the training process).
        shuffle_buffer: windows held in the shuffle buffer.
        state_norm: normalization of states: mean_std | min_max | quantile | identity.
        action_norm: normalization of actions (min_max and quantile map to [-1, 1]).
        generate: demo generation used by the default job when `root` is empty.
        sources: a mixture of datasets (possibly of different robots); when set, `root` is not read.
        balance: weights | size (multiply each source's weight by its frame count).
        augment: per-camera training augmentation; the "default" entry covers cameras without their own.
        features: a feature cache dir made by `dit-data embed` (cached frozen-encoder tokens; needs
            policy.vision.freeze=all; bypassed, with a log line, while any augmentation is on). null = off.
        order: part (each rank and DataLoader worker streams its own shards) | global (one global sample
            order, a function of the seed and the global sample index only, so a resume at another world
            size or worker count sees exactly the samples an uninterrupted run would; every part reads every
            shard's index and decodes the episodes its batches need). Both give one process the same order.
        max_corrupt_fraction: corrupt records (episodes, or whole unreadable shards) are skipped and counted
            until they are more than this fraction of the records read (per source and data part, checked after
            20 records and at the end of every pass); then the run stops with an error naming the shards.
        rephrase: training-time rephrasings per instruction (`dit_policy.data.rephrase`): each window's
            instruction is drawn from itself and this many rewrites, none of them (or one word from) any
            evaluation phrasing; 0 = the demos' instructions only.
        cache_dir: a local directory keeping a copy of every remote shard read (null: stream them).
        segment_start_weight: each language segment's first `policy.action_horizon` windows (the chunks that
            start a subtask: where the arm heads first) are cut this many times; 1 = every window once.
    """

    root: str = "data/mt10"
    sources: list[SourceConfig] = field(default_factory=list)
    balance: str = "weights"
    augment: dict[str, AugmentConfig] = field(default_factory=lambda: {"default": AugmentConfig()})
    num_workers: int = 1
    shuffle_buffer: int = 20000
    state_norm: str = "mean_std"
    action_norm: str = "min_max"
    generate: GenerateConfig = field(default_factory=GenerateConfig)
    features: str | None = None
    order: str = "part"
    max_corrupt_fraction: float = 0.25
    rephrase: int = 0
    cache_dir: str | None = None
    segment_start_weight: int = 1

    def __post_init__(self) -> None:
        check(1 <= self.segment_start_weight <= 100, "data.segment_start_weight", "must be in [1, 100]")
        check(0 <= self.rephrase <= 1000, "data.rephrase", "must be in [0, 1000]")
        check(self.order in ("part", "global"), "data.order", "must be 'part' or 'global'")
        check(self.state_norm in NORM_MODES, "data.state_norm", f"must be one of {NORM_MODES}")
        check(self.action_norm in NORM_MODES, "data.action_norm", f"must be one of {NORM_MODES}")
        check(self.num_workers >= 0, "data.num_workers", "must be >= 0")
        check(self.shuffle_buffer >= 1, "data.shuffle_buffer", "must be >= 1")
        check(self.balance in ("weights", "size"), "data.balance", "must be 'weights' or 'size'")
        check(0.0 <= self.max_corrupt_fraction <= 1.0, "data.max_corrupt_fraction", "must be in [0, 1]")
        for i, src in enumerate(self.sources):
            check(bool(src.path), f"data.sources[{i}].path", "must be a dataset directory")
            check(src.weight >= 0, f"data.sources[{i}].weight", "must be >= 0")
        check(not self.sources or sum(s.weight for s in self.sources) > 0, "data.sources",
               "weights must have a positive sum")
