"""Per-embodiment normalization of states and actions.

Stats come from a dataset manifest (mean/std/min/max/q01/q99 per dimension) and travel with every
checkpoint as normalization.json. Modes:
    mean_std  x -> (x - mean) / std
    min_max   x -> 2 (x - min) / (max - min) - 1         (in [-1, 1] on the data)
    quantile  x -> 2 (x - q01) / (q99 - q01) - 1, clipped to [-1.5, 1.5]
    identity  x -> x
Dimensions with (near) zero spread are only shifted, never divided by ~0.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

_EPS = 1e-6
STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")


@dataclass
class FieldNorm:
    """Affine normalization of one field (state or action): y = (x - offset) / scale."""

    mode: str
    offset: np.ndarray  # [D]
    scale: np.ndarray  # [D]
    clip: float | None = None

    @classmethod
    def from_stats(cls, stats: dict, mode: str) -> FieldNorm:
        s = {k: np.asarray(v, dtype=np.float64) for k, v in stats.items() if k in STAT_KEYS}
        dim = len(s["mean"])
        if mode == "mean_std":
            offset, scale, clip = s["mean"], s["std"], None
        elif mode == "min_max":
            offset, scale, clip = (s["max"] + s["min"]) / 2, (s["max"] - s["min"]) / 2, None
        elif mode == "quantile":
            offset, scale, clip = (s["q99"] + s["q01"]) / 2, (s["q99"] - s["q01"]) / 2, 1.5
        elif mode == "identity":
            offset, scale, clip = np.zeros(dim), np.ones(dim), None
        else:
            raise ValueError(f"unknown normalization mode '{mode}'")
        scale = np.where(scale < _EPS, 1.0, scale)
        return cls(mode, offset.astype(np.float32), scale.astype(np.float32), clip)

    _tensors: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def tensors(self, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        """(offset, scale) as float32 tensors on `device`, made once per device (inference calls this on
        every chunk)."""
        key = str(device)
        if key not in self._tensors:
            self._tensors[key] = (torch.as_tensor(self.offset, device=device),
                                  torch.as_tensor(self.scale, device=device))
        return self._tensors[key]

    def normalize(self, x):
        if isinstance(x, torch.Tensor):
            offset, scale = self.tensors(x.device)
            y = (x - offset) / scale
            return y.clamp(-self.clip, self.clip) if self.clip else y
        y = (x - self.offset) / self.scale
        return np.clip(y, -self.clip, self.clip) if self.clip else y

    def unnormalize(self, y):
        if isinstance(y, torch.Tensor):
            offset, scale = self.tensors(y.device)
            return y * scale + offset
        return y * self.scale + self.offset


def pooled_stats(stats: list[dict], frames: list[int]) -> dict:
    """One set of {"state", "action"} stats for several datasets of one embodiment, weighted by their frame
    counts: the pooled mean and std (exact), the widest min and max (exact), and the widest q01 and q99 (a
    bound: the pooled quantiles lie between the datasets' own)."""
    if len(stats) != len(frames) or not stats or min(frames) <= 0:
        raise ValueError(f"pooled_stats needs one positive frame count per dataset, got {frames}")
    w = np.asarray(frames, np.float64) / float(sum(frames))
    out = {}
    for part in ("state", "action"):
        s = {k: np.stack([np.asarray(d[part][k], np.float64) for d in stats]) for k in STAT_KEYS}  # (n, D)
        mean = w @ s["mean"]
        var = w @ (s["std"] ** 2 + s["mean"] ** 2) - mean**2
        out[part] = {"mean": mean, "std": np.sqrt(np.maximum(var, 0.0)), "min": s["min"].min(0),
                     "max": s["max"].max(0), "q01": s["q01"].min(0), "q99": s["q99"].max(0)}
        out[part] = {k: [float(x) for x in v] for k, v in out[part].items()}
    return out


class Normalizer:
    """Normalization of one embodiment's state and action, built from manifest stats."""

    def __init__(self, embodiment: str, stats: dict, state_mode: str, action_mode: str):
        for part in ("state", "action"):
            missing = [k for k in STAT_KEYS if k not in stats.get(part, {})]
            if missing:
                raise ValueError(f"normalization stats for '{embodiment}' lack {part}.{missing}")
        self.embodiment = embodiment
        self.stats = {f: {k: [float(v) for v in stats[f][k]] for k in STAT_KEYS} for f in ("state", "action")}
        self.state_mode, self.action_mode = state_mode, action_mode
        self.state = FieldNorm.from_stats(self.stats["state"], state_mode)
        self.action = FieldNorm.from_stats(self.stats["action"], action_mode)

    def to_dict(self) -> dict:
        return {
            "embodiment": self.embodiment,
            "state_mode": self.state_mode,
            "action_mode": self.action_mode,
            "stats": self.stats,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        try:
            return cls(d["embodiment"], d["stats"], d["state_mode"], d["action_mode"])
        except KeyError as err:
            raise ValueError(f"normalization.json lacks key {err}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except json.JSONDecodeError as err:
            raise ValueError(f"corrupt normalization file {path}: {err}") from None

    def differs_from(self, other: Normalizer, rtol: float = 1e-3) -> list[str]:
        """Names of the stats that differ from `other`'s (empty if they match)."""
        out = []
        for f in ("state", "action"):
            for k in STAT_KEYS:
                a, b = np.asarray(self.stats[f][k]), np.asarray(other.stats[f][k])
                if a.shape != b.shape or not np.allclose(a, b, rtol=rtol, atol=1e-6):
                    out.append(f"{f}.{k}")
        return out

    def warn_if_differs(self, other: Normalizer, what: str) -> None:
        diff = self.differs_from(other)
        if diff:
            warnings.warn(
                f"normalization stats of {what} differ from the checkpoint's ({', '.join(diff)}); "
                "the checkpoint's stats are used",
                stacklevel=2,
            )
