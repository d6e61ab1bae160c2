"""The batched training augmentation: per-sample draws, one crop per sample history, exact colour maths."""

from __future__ import annotations

import torch

from dit_policy.config import AugmentConfig
from dit_policy.data.images import Augmenter


def _frames(b: int = 6, t: int = 2, hw: int = 32) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    one = torch.randint(0, 256, (b, 1, 3, hw, hw), dtype=torch.uint8, generator=g)
    return one.expand(b, t, 3, hw, hw).contiguous()  # (B, To, 3, h, w), the same image at every step


def test_crop_is_shared_by_a_samples_frames_and_differs_between_samples() -> None:
    aug = Augmenter({"default": AugmentConfig(crop_scale=0.5, brightness=0, contrast=0, saturation=0, hue=0)},
                    ["cam"])
    x = _frames()
    x[1] = x[0]  # two samples with the same image get different crops
    out = aug("cam", x, seed=3)
    assert out.shape == x.shape and out.dtype == torch.uint8
    assert torch.equal(out[:, 0], out[:, 1])  # same crop for both history frames
    assert not torch.equal(out[0], out[1])
    assert not torch.equal(out, x)
    assert torch.equal(out, aug("cam", x, seed=3)) and not torch.equal(out, aug("cam", x, seed=4))


def test_no_crop_and_no_jitter_is_identity_and_brightness_is_a_scale() -> None:
    x = _frames()
    off = AugmentConfig(crop_scale=1.0, brightness=0, contrast=0, saturation=0, hue=0)
    assert torch.equal(Augmenter({"default": off}, ["cam"])("cam", x, 0), x)
    bright = Augmenter({"default": AugmentConfig(crop_scale=1.0, brightness=0.5, contrast=0, saturation=0,
                                                 hue=0)}, ["cam"])
    out = bright("cam", x, 1).float()
    for b in range(x.shape[0]):  # one factor per sample, where no pixel saturates
        keep = (x[b] > 0) & (out[b] < 255)
        ratio = out[b][keep] / x[b][keep].float()
        assert (ratio.max() - ratio.min()) < 0.05 + 2.0 / x[b][keep].float().min()


def test_saturation_zero_range_gives_grey_and_hue_keeps_grey() -> None:
    x = _frames()
    grey = Augmenter({"default": AugmentConfig(crop_scale=1.0, brightness=0, contrast=0, saturation=1.0,
                                               hue=0)}, ["cam"])
    out = grey("cam", x, 5)  # factor in [0, 2]: changed, still uint8
    assert out.dtype == torch.uint8 and not torch.equal(out, x)
    g = x[:, :, :1].expand_as(x).contiguous()  # a grey image (R = G = B) has no hue to turn
    hue = Augmenter({"default": AugmentConfig(crop_scale=1.0, brightness=0, contrast=0, saturation=0,
                                              hue=0.5)}, ["cam"])
    assert (hue("cam", g, 2).int() - g.int()).abs().max() <= 1
    assert not torch.equal(hue("cam", x, 2), x)


def test_global_rng_untouched_and_unconfigured_cameras_pass_through() -> None:
    x = _frames()
    aug = Augmenter({"default": AugmentConfig(enabled=False), "wrist": AugmentConfig()}, ["front", "wrist"])
    before = torch.random.get_rng_state()
    assert torch.equal(aug("front", x, 0), x) and not torch.equal(aug("wrist", x, 0), x)
    assert torch.equal(torch.random.get_rng_state(), before)
