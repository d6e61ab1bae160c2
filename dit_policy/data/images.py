"""Camera frames in the stream: decode per episode (in the DataLoader workers) and augment per sample.

Augmentation is training-only: a random resized crop (same crop for every frame of a sample's history) and
colour jitter, per camera, drawn from the stream's own seeded RNG so the global torch RNG (diffusion noise,
resumable) is never touched.
"""

from __future__ import annotations

import numpy as np
import torch
from torchvision.transforms import v2

from dit_policy.data.codecs import decode_frames


def decode_cameras(sample: dict, cameras: list[dict], length: int) -> dict[str, np.ndarray]:
    """{camera: uint8 [T, h, w, 3]} for the manifest camera entries `cameras` ({"name", "file", ...})."""
    key = sample.get("__key__", "?")
    out = {}
    for cam in cameras:
        data = sample.get(cam["file"])
        if data is None:
            raise ValueError(f"sample {key} lacks camera file {cam['file']}")
        frames = decode_frames(data)  # (T, h, w, 3)
        if frames.shape[0] != length:
            raise ValueError(f"sample {key}: camera {cam['name']} has {frames.shape[0]} frames, state has {length}")
        out[cam["name"]] = frames
    return out


class Augmenter:
    """Per-camera training augmentation of uint8 (To, 3, h, w) frame stacks."""

    def __init__(self, configs: dict, cameras: list[str]):
        self.transforms = {}
        for cam in cameras:
            cfg = configs.get(cam, configs.get("default"))
            if cfg is None or not cfg.enabled:
                continue
            ops = []
            if cfg.crop_scale < 1.0:
                ops.append(_SameSizeCrop(cfg.crop_scale))
            if max(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue) > 0:
                ops.append(v2.ColorJitter(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue))
            if ops:
                self.transforms[cam] = v2.Compose(ops)

    def __call__(self, cam: str, frames: torch.Tensor, seed: int) -> torch.Tensor:
        """frames uint8 (To, 3, h, w) -> augmented, same shape; `seed` makes it reproducible."""
        t = self.transforms.get(cam)
        if t is None:
            return frames
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return t(frames)


class _SameSizeCrop(torch.nn.Module):
    """RandomResizedCrop back to the input size (square aspect), the same crop for all leading frames."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = scale

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        h, w = frames.shape[-2:]
        return v2.RandomResizedCrop((h, w), scale=(self.scale, 1.0), ratio=(1.0, 1.0), antialias=True)(frames)


def stack_images(items: list[dict], augment: Augmenter | None, seeds: list[int]) -> dict[str, torch.Tensor]:
    """Windows' images {cam: uint8 [To, h, w, 3]} -> {cam: uint8 (B, To, 3, h, w)}, augmented if asked."""
    out = {}
    for cam in items[0]["images"]:
        frames = torch.from_numpy(np.stack([it["images"][cam] for it in items])).permute(0, 1, 4, 2, 3)
        if augment is not None:  # (B, To, 3, h, w)
            frames = torch.stack([augment(cam, f, s) for f, s in zip(frames, seeds)])
        out[cam] = frames.contiguous()
    return out
