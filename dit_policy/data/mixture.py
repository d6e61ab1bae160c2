"""Weighted mixtures of episode sources, possibly of different embodiments, into padded batches.

    source_1 windows ─┐
    source_2 windows ─┼─▶ pick a source per window with probability ∝ weight (seeded) ─▶ collate_windows
    ...              ─┘      (pads state/action to the widest embodiment, with per-dim masks)

Each source keeps its own shard split, normalization and shuffle buffer. With `balance="size"` the weights
are multiplied by each source's frame count, so every frame is equally likely whatever its source.

Cameras: `policy.vision.cameras` is the union over the sources; each source decodes the subset its manifest
lists (none for a state-only robot), and a batch pads a window's missing cameras with zeros and marks them in
obs["image_mask"] (see `collate_windows`). A policy camera that no source has is an error.
"""

from __future__ import annotations

import random
from collections.abc import Iterator

from torch.utils.data import IterableDataset

from dit_policy.data.global_order import part_batches
from dit_policy.data.images import Augmenter
from dit_policy.data.normalize import Normalizer, pooled_stats
from dit_policy.data.stream import EpisodeWindowStream, collate_windows, global_split, shard_urls, split_part


def mixture_weights(weights: list[float], frames: list[int], balance: str) -> list[float]:
    """Normalized sampling probabilities of the sources."""
    if len(weights) != len(frames):
        raise ValueError(f"{len(weights)} weights for {len(frames)} sources")
    if balance not in ("weights", "size"):
        raise ValueError(f"data.balance must be 'weights' or 'size', got '{balance}'")
    if any(w < 0 for w in weights) or sum(weights) <= 0:
        raise ValueError(f"source weights must be >= 0 with a positive sum, got {weights}")
    raw = [w * f for w, f in zip(weights, frames)] if balance == "size" else list(weights)
    total = sum(raw)
    return [r / total for r in raw]


class MixtureStream(IterableDataset):
    """Batches drawn from several EpisodeWindowStreams by weight.

    Args:
        sources: one stream per dataset (their own batch_size is unused).
        probs: sampling probability of each source (see `mixture_weights`).
        embodiments: embodiment names in id order (the policy's adapter order).
        batch_size: windows per batch.
        seed: mixture seed.
        cameras: the union of the sources' cameras, in policy order (empty = state only).
        augment: training augmentation of those cameras (None = none).
    """

    def __init__(self, sources: list[EpisodeWindowStream], probs: list[float], embodiments: list[str],
                 batch_size: int, seed: int = 0, cameras: list[str] | None = None, augment: Augmenter | None = None):
        if not sources or len(sources) != len(probs):
            raise ValueError(f"{len(sources)} sources for {len(probs)} probabilities")
        self.sources, self.probs, self.embodiments = sources, probs, embodiments
        self.batch_size, self.seed = batch_size, seed
        self.cameras, self.augment = list(cameras or []), augment
        self.state_dim = max(s.state_dim for s in sources)
        self.action_dim = max(s.action_dim for s in sources)
        self.resample = all(s.resample for s in sources)
        self.order = sources[0].order
        if any(s.order != self.order for s in sources):
            raise ValueError("every source of a mixture needs the same data.order")
        self.start_sample = 0  # global samples already consumed (data.order=global resume)

    @property
    def corrupt(self) -> int:
        return sum(s.corrupt for s in self.sources)

    def __iter__(self) -> Iterator[dict]:
        if self.order == "global":
            part, parts = global_split()

            def collate_global(windows: list[dict], i0: int) -> dict:
                rng = random.Random((self.seed + 3) * 104_729 + i0)  # the draws of the batch from sample i0
                return collate_windows(windows, self.embodiments, self.state_dim, self.action_dim, self.corrupt,
                                       self.augment, rng, self.cameras)

            yield from part_batches(self.sources, self.probs, self.seed, self.batch_size, self.start_sample, part,
                                    parts, collate_global)
            return
        part, parts = split_part()
        iters = [s.windows(part, parts) for s in self.sources]
        rng = random.Random(self.seed * 1_000_003 + part)
        aug_rng = random.Random((self.seed + 3) * 104_729 + part)  # augmentation draws, apart from source picks
        active = [i for i, p in enumerate(self.probs) if p > 0]
        batch: list[dict] = []

        def collate() -> dict:
            return collate_windows(batch, self.embodiments, self.state_dim, self.action_dim, self.corrupt,
                                   self.augment, aug_rng, self.cameras)

        while active:
            k = rng.choices(active, weights=[self.probs[i] for i in active])[0]
            try:
                batch.append(next(iters[k]))
            except StopIteration:  # a finite source ran out (single-pass streams only)
                active.remove(k)
                continue
            if len(batch) == self.batch_size:
                yield collate()
                batch = []
        if batch:
            yield collate()


def embodiments_and_normalizers(manifests: list[dict], state_mode: str, action_mode: str):
    """Embodiment specs in first-seen order and one Normalizer per embodiment.

    Two sources of one embodiment must agree on its dims; their stats are pooled (`pooled_stats`, weighted by
    frames), so each source's states normalize as one dataset's would (e.g. LIBERO's four suites on one scene
    layout: objects absent from one suite are present in another).
    """
    specs: dict[str, dict] = {}
    groups: dict[str, list[dict]] = {}
    for m in manifests:
        emb = m["embodiment"]
        name = emb["name"]
        if name in specs and (emb["state_dim"], emb["action_dim"]) != (specs[name]["state_dim"],
                                                                       specs[name]["action_dim"]):
            raise ValueError(f"two sources of embodiment '{name}' disagree on dims: "
                             f"{specs[name]['state_dim']}/{specs[name]['action_dim']} vs "
                             f"{emb['state_dim']}/{emb['action_dim']}")
        specs.setdefault(name, emb)
        groups.setdefault(name, []).append(m)
    norms = {}
    for name, ms in groups.items():
        stats = ms[0]["stats"] if len(ms) == 1 else pooled_stats(
            [m["stats"] for m in ms], [int(m.get("num_frames") or 1) for m in ms])
        norms[name] = Normalizer(name, stats, state_mode, action_mode)
    return list(specs.values()), norms


def _manifest_cameras(manifest: dict) -> dict[str, dict]:
    return {c["name"]: c for c in manifest["embodiment"].get("cameras", []) if isinstance(c, dict)}


def source_cameras(root: str, manifest: dict, cameras: list[str]) -> list[dict]:
    """The manifest camera entries of those of `cameras` the dataset has, in `cameras` order."""
    have = _manifest_cameras(manifest)
    return [have[c] for c in cameras if c in have]


def check_cameras(roots: list[str], manifests: list[dict], cameras: list[str]) -> None:
    """Every camera of `cameras` is in some source, at one frame size; else an error naming it."""
    have = [_manifest_cameras(m) for m in manifests]
    missing = [c for c in cameras if not any(c in h for h in have)]
    if missing:
        found = sorted(set().union(*have))
        where = f"dataset {roots[0]} has no camera(s) {missing} (it has {found})" if len(roots) == 1 else \
            f"no dataset of the mixture {roots} has camera(s) {missing} (they have {found})"
        raise ValueError(f"{where}; generate one with --cameras {','.join(missing)} or change policy.vision.cameras")
    for c in cameras:
        sizes = {(int(h[c]["height"]), int(h[c]["width"])) for h in have if c in h}
        if len(sizes) > 1:
            raise ValueError(f"camera '{c}' has frame sizes {sorted(sizes)} in {roots}; render every source of a "
                             "camera at one --image-size")


def served_cameras(manifests: list[dict], cameras: list[str]) -> dict[str, list[str]]:
    """Embodiment name -> the cameras of `cameras` its sources have (union), in `cameras` order."""
    out: dict[str, set] = {}
    for m in manifests:
        out.setdefault(m["embodiment"]["name"], set()).update(_manifest_cameras(m))
    return {name: [c for c in cameras if c in have] for name, have in out.items()}


def build_stream(roots: list[str], manifests: list[dict], weights: list[float], balance: str,
                 normalizers: dict[str, Normalizer], embodiments: list[str], obs_horizon: int,
                 action_horizon: int, batch_size: int, shuffle_buffer: int, seed: int, resample: bool = True,
                 cameras: list[str] | None = None, augment: dict | None = None, features=None,
                 order: str = "part", max_corrupt_fraction: float = 0.25, cache_dir: str | None = None,
                 start_weight: int = 1):
    """The training stream: one EpisodeWindowStream, or a MixtureStream over several sources.

    `features` (a FeatureStore, one source only) replaces the cameras' frames by cached backbone tokens.

    `cameras` (the policy's, the union over sources) are decoded in the workers, each source its own subset;
    `augment` (per-camera AugmentConfig, None = off) is training-only. `order`: "part" or "global" (see
    dit_policy/data/global_order.py). `max_corrupt_fraction`: per source, see EpisodeWindowStream. Roots may be
    URLs (`dit_policy.data.remote`); `cache_dir` keeps local copies of remote shards. `start_weight`: copies
    of each segment's first `action_horizon` windows (`windows.cut_windows`).
    """
    cameras = list(cameras or [])
    check_cameras(roots, manifests, cameras)
    if features is not None and len(roots) != 1:
        raise ValueError("cached features (data.features) support one dataset, not a mixture")
    streams = []
    for k, (root, m) in enumerate(zip(roots, manifests)):
        emb = m["embodiment"]
        cams = source_cameras(root, m, cameras)
        augmenter = Augmenter(augment, [c["name"] for c in cams]) if (augment and cams) else None
        streams.append(EpisodeWindowStream(
            shard_urls(root, m), normalizers[emb["name"]], emb["state_dim"], emb["action_dim"], obs_horizon,
            action_horizon, batch_size, shuffle_buffer, seed=seed + 7 * k, resample=resample,
            embodiments=embodiments, cameras=cams, augment=augmenter, features=features, order=order,
            max_corrupt_fraction=max_corrupt_fraction, cache_dir=cache_dir, start_weight=start_weight))
    if len(streams) == 1:
        return streams[0]
    probs = mixture_weights(weights, [int(m["num_frames"]) for m in manifests], balance)
    augmenter = Augmenter(augment, cameras) if (augment and cameras) else None
    return MixtureStream(streams, probs, embodiments, batch_size, seed, cameras, augmenter)
