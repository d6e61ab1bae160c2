"""Weighted mixtures of episode sources, possibly of different embodiments, into padded batches.

    source_1 windows ─┐
    source_2 windows ─┼─▶ pick a source per window with probability ∝ weight (seeded) ─▶ collate_windows
    ...              ─┘      (pads state/action to the widest embodiment, with per-dim masks)

Each source keeps its own shard split, normalization and shuffle buffer. With `balance="size"` the weights
are multiplied by each source's frame count, so every frame is equally likely whatever its source.
"""

from __future__ import annotations

import random
from collections.abc import Iterator

from torch.utils.data import IterableDataset

from dit_policy.data.images import Augmenter
from dit_policy.data.normalize import Normalizer
from dit_policy.data.stream import EpisodeWindowStream, collate_windows, shard_urls, split_part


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
    """

    def __init__(self, sources: list[EpisodeWindowStream], probs: list[float], embodiments: list[str],
                 batch_size: int, seed: int = 0):
        if not sources or len(sources) != len(probs):
            raise ValueError(f"{len(sources)} sources for {len(probs)} probabilities")
        self.sources, self.probs, self.embodiments = sources, probs, embodiments
        self.batch_size, self.seed = batch_size, seed
        self.state_dim = max(s.state_dim for s in sources)
        self.action_dim = max(s.action_dim for s in sources)
        self.resample = all(s.resample for s in sources)

    @property
    def corrupt(self) -> int:
        return sum(s.corrupt for s in self.sources)

    def __iter__(self) -> Iterator[dict]:
        part, parts = split_part()
        iters = [s.windows(part, parts) for s in self.sources]
        rng = random.Random(self.seed * 1_000_003 + part)
        active = [i for i, p in enumerate(self.probs) if p > 0]
        batch: list[dict] = []
        while active:
            k = rng.choices(active, weights=[self.probs[i] for i in active])[0]
            try:
                batch.append(next(iters[k]))
            except StopIteration:  # a finite source ran out (single-pass streams only)
                active.remove(k)
                continue
            if len(batch) == self.batch_size:
                yield collate_windows(batch, self.embodiments, self.state_dim, self.action_dim, self.corrupt)
                batch = []
        if batch:
            yield collate_windows(batch, self.embodiments, self.state_dim, self.action_dim, self.corrupt)


def embodiments_and_normalizers(manifests: list[dict], state_mode: str, action_mode: str):
    """Embodiment specs in first-seen order and one Normalizer per embodiment (from its first source).

    Two sources of one embodiment must agree on its dims; differing stats warn (the first source's win).
    """
    specs: dict[str, dict] = {}
    norms: dict[str, Normalizer] = {}
    for m in manifests:
        emb = m["embodiment"]
        name = emb["name"]
        norm = Normalizer(name, m["stats"], state_mode, action_mode)
        if name not in specs:
            specs[name], norms[name] = emb, norm
            continue
        if (emb["state_dim"], emb["action_dim"]) != (specs[name]["state_dim"], specs[name]["action_dim"]):
            raise ValueError(f"two sources of embodiment '{name}' disagree on dims: "
                             f"{specs[name]['state_dim']}/{specs[name]['action_dim']} vs "
                             f"{emb['state_dim']}/{emb['action_dim']}")
        norms[name].warn_if_differs(norm, f"another source of '{name}'")
    return list(specs.values()), norms


def source_cameras(root: str, manifest: dict, cameras: list[str]) -> list[dict]:
    """The manifest camera entries of `cameras`; a camera the dataset lacks is an error naming it."""
    have = {c["name"]: c for c in manifest["embodiment"].get("cameras", []) if isinstance(c, dict)}
    missing = [c for c in cameras if c not in have]
    if missing:
        raise ValueError(f"dataset {root} has no camera(s) {missing} (it has {sorted(have)}); generate it with "
                         f"--cameras {','.join(cameras)} or change policy.vision.cameras")
    return [have[c] for c in cameras]


def build_stream(roots: list[str], manifests: list[dict], weights: list[float], balance: str,
                 normalizers: dict[str, Normalizer], embodiments: list[str], obs_horizon: int,
                 action_horizon: int, batch_size: int, shuffle_buffer: int, seed: int, resample: bool = True,
                 cameras: list[str] | None = None, augment: dict | None = None):
    """The training stream: one EpisodeWindowStream, or a MixtureStream over several sources.

    `cameras` are decoded in the workers; `augment` (per-camera AugmentConfig, None = off) is training-only.
    """
    streams = []
    for k, (root, m) in enumerate(zip(roots, manifests)):
        emb = m["embodiment"]
        cams = source_cameras(root, m, list(cameras or []))
        augmenter = Augmenter(augment, [c["name"] for c in cams]) if (augment and cams) else None
        streams.append(EpisodeWindowStream(
            shard_urls(root, m), normalizers[emb["name"]], emb["state_dim"], emb["action_dim"], obs_horizon,
            action_horizon, batch_size, shuffle_buffer, seed=seed + 7 * k, resample=resample,
            embodiments=embodiments, cameras=cams, augment=augmenter))
    if len(streams) == 1:
        return streams[0]
    probs = mixture_weights(weights, [int(m["num_frames"]) for m in manifests], balance)
    return MixtureStream(streams, probs, embodiments, batch_size, seed)
