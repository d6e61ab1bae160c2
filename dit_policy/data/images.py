"""Camera frames in the stream: decode per episode (in the DataLoader workers) and augment per batch.

Augmentation is training-only: a random resized crop (the same crop for every frame of a sample's history)
and colour jitter (brightness, contrast, saturation, hue), per camera, with each sample's own random
draws. It runs batched (one `grid_sample` for the crops, broadcast arithmetic and a 3x3 YIQ rotation for the
colours), about 10x faster than per-sample torchvision transforms, which made the loader the bottleneck of
small encoders. Draws come from a `torch.Generator` seeded by the stream's own RNG, so the global torch RNG
(diffusion noise, resumable) is never touched.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange

from dit_policy.data.codecs import decode_frames

_GRAY = torch.tensor([0.299, 0.587, 0.114])  # ITU-R 601 luma, as torchvision's rgb_to_grayscale
_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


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
    """Per-camera training augmentation of uint8 (B, To, 3, h, w) batches.

    Args:
        configs: camera name -> AugmentConfig; "default" covers cameras without their own entry.
        cameras: the cameras the stream yields.
    """

    def __init__(self, configs: dict, cameras: list[str]):
        self.configs = {}
        for cam in cameras:
            cfg = configs.get(cam, configs.get("default"))
            if cfg is None or not cfg.enabled:
                continue
            if cfg.crop_scale < 1.0 or max(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue) > 0:
                self.configs[cam] = cfg
        self.cameras = list(cameras)

    def __call__(self, cam: str, frames: torch.Tensor, seed: int) -> torch.Tensor:
        """frames uint8 (B, To, 3, h, w) -> augmented, same shape and dtype; `seed` makes it reproducible."""
        cfg = self.configs.get(cam)
        if cfg is None:
            return frames
        g = torch.Generator().manual_seed(seed * 31 + self.cameras.index(cam))
        b, t, _, h, w = frames.shape
        x = frames.float() / 255.0  # (B, To, 3, h, w) in [0, 1]
        if cfg.crop_scale < 1.0:
            x = _random_crops(x, cfg.crop_scale, g)
        if max(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue) > 0:
            x = _colour_jitter(x, cfg, g)
        return (x.clamp_(0.0, 1.0) * 255.0).round_().to(torch.uint8)


def _uniform(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)  # (n,)


def _random_crops(x: torch.Tensor, min_area: float, g: torch.Generator) -> torch.Tensor:
    """Square crops of area fraction U(min_area, 1) at uniform positions, resized back (bilinear).
    x (B, To, 3, h, w) float -> same shape; one crop per sample, shared by its To frames."""
    b, t, c, h, w = x.shape
    side = _uniform(b, min_area, 1.0, g).sqrt()  # (B,) crop side as a fraction of the image side
    shift = (1.0 - side) * _uniform(2 * b, -1.0, 1.0, g).view(2, b)  # (2, B) centre offset, normalized coords
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 1, 1] = side, side
    theta[:, 0, 2], theta[:, 1, 2] = shift[0], shift[1]
    flat = rearrange(x, "b t c h w -> b (t c) h w")  # (B, To*3, h, w)
    grid = F.affine_grid(theta, list(flat.shape), align_corners=False)  # (B, h, w, 2)
    out = F.grid_sample(flat, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return rearrange(out, "b (t c) h w -> b t c h w", t=t)


def _colour_jitter(x: torch.Tensor, cfg, g: torch.Generator) -> torch.Tensor:
    """Brightness, contrast, saturation (factors U(1-s, 1+s)) then hue (a YIQ rotation by U(-h, h) turns),
    one draw per sample, applied to all its frames. x (B, To, 3, h, w) in [0, 1] -> same shape (unclamped).

    All four are affine in RGB, so they fold into one per-sample 3x3 matrix and an offset:
    hue(sat(contrast(bright(x)))) = c*b*H@S@x + (1-c)*b*mean_gray(x), since S and H keep grey (1,1,1).
    (torchvision clamps to [0, 1] after each step; here only the result is clamped.)
    """
    b, t, _, h, w = x.shape

    def factor(strength: float) -> torch.Tensor:
        if strength <= 0:
            return torch.ones(b)
        return _uniform(b, max(0.0, 1.0 - strength), 1.0 + strength, g)  # (B,)

    bright, contrast, sat = factor(cfg.brightness), factor(cfg.contrast), factor(cfg.saturation)
    eye = torch.eye(3).expand(b, 3, 3)
    s_mat = sat.view(b, 1, 1) * eye + (1 - sat).view(b, 1, 1) * _GRAY.view(1, 1, 3)  # (B, 3, 3)
    m = s_mat
    if cfg.hue > 0:
        angle = _uniform(b, -cfg.hue, cfg.hue, g) * 2.0 * math.pi  # (B,)
        rot = torch.zeros(b, 3, 3)
        rot[:, 0, 0] = 1.0
        rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = angle.cos(), -angle.sin(), angle.sin(), angle.cos()
        m = torch.linalg.inv(_RGB_TO_YIQ) @ rot @ _RGB_TO_YIQ @ s_mat  # (B, 3, 3)
    m = (contrast * bright).view(b, 1, 1) * m
    flat = rearrange(x, "b t c h w -> b c (t h w)")  # (B, 3, To*h*w)
    mean = (_GRAY.view(1, 3, 1) * rearrange(x, "b t c h w -> b c t (h w)").mean(-1)).sum(1)  # (B, To)
    offset = ((1 - contrast) * bright).view(b, 1) * mean  # (B, To)
    out = torch.bmm(m, flat)  # (B, 3, To*h*w)
    out = rearrange(out, "b c (t h w) -> b t c h w", t=t, h=h)
    return out + offset.view(b, t, 1, 1, 1)


def stack_images(items: list[dict], cameras: list[str], augment: Augmenter | None, seed: int
                 ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Windows' images {cam: uint8 [To, h, w, 3]} -> ({cam: uint8 (B, To, 3, h, w)}, {cam: (B,) bool}).

    A window without a camera (a robot that lacks it) gets zeros there and False in the presence mask; a
    camera no window has is left out of the images (its mask is all False). Augmented if asked.
    """
    images, masks = {}, {}
    for cam in cameras:
        have = [i for i, it in enumerate(items) if cam in it.get("images", {})]
        masks[cam] = torch.zeros(len(items), dtype=torch.bool)
        masks[cam][have] = True
        if not have:
            continue
        if len(have) == len(items):
            stacked = np.stack([it["images"][cam] for it in items])  # (B, To, h, w, 3)
        else:
            first = items[have[0]]["images"][cam]
            stacked = np.zeros((len(items), *first.shape), dtype=first.dtype)  # (B, To, h, w, 3), zero padding
            for i in have:
                if items[i]["images"][cam].shape != first.shape:
                    raise ValueError(f"camera '{cam}' has frames of shape {items[i]['images'][cam].shape[1:3]} "
                                     f"and {first.shape[1:3]} in one batch; render every source at one size")
                stacked[i] = items[i]["images"][cam]
        frames = torch.from_numpy(stacked).permute(0, 1, 4, 2, 3)  # (B, To, 3, h, w)
        if augment is not None:
            frames = augment(cam, frames, seed)
        images[cam] = frames.contiguous()
    return images, masks
