"""Cameras end to end: image round trip through shards and stream, train-only augmentation, a policy that
sees images (trains, predicts, saves and loads exactly)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data_tools.shards import Episode, load_manifest, write_dataset
from dit_policy.config import AugmentConfig, DiTConfig, PolicyConfig
from dit_policy.data.codecs import encode_frames, file_name
from dit_policy.data.mixture import build_stream, embodiments_and_normalizers
from dit_policy.data.windows import window_indices
from dit_policy.models.policy import Policy
from dit_policy.models.vision import VisionConfig

pytestmark = pytest.mark.usefixtures("one_thread")
CAMS = ["front", "wrist"]
S, A, HW = 4, 2, 32


@pytest.fixture(scope="module")
def image_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("img") / "cams"
    rng = np.random.default_rng(0)
    frames_by_key = {}

    def eps():
        for i in range(4):
            t = 6 + i
            frames = {c: rng.integers(0, 256, size=(t, HW, HW, 3), dtype=np.uint8) for c in CAMS}
            key = f"ep__{i:03d}"
            frames_by_key[key] = frames
            meta = {
                "dataset": "cams",
                "embodiment": "cam_bot",
                "task": "look",
                "fps": 10,
                "instruction": "look",
                "segments": [{"start": 0, "end": t, "instruction": "look"}],
            }
            extras = {file_name(c, "png"): encode_frames(frames[c], "png") for c in CAMS}
            yield Episode(
                key,
                meta,
                rng.normal(size=(t, S)).astype(np.float32),
                rng.uniform(-1, 1, size=(t, A)).astype(np.float32),
                extras,
            )

    cams = [{"name": c, "height": HW, "width": HW, "codec": "png", "file": file_name(c, "png")} for c in CAMS]
    emb = {
        "name": "cam_bot",
        "state_dim": S,
        "action_dim": A,
        "state_names": list("abcd"),
        "action_names": ["x", "y"],
        "fps": 10,
        "action_space": "joint",
        "cameras": cams,
    }
    write_dataset(
        root,
        eps(),
        embodiment=emb,
        dataset_name="cams",
        tasks=["look"],
        instructions={"look": {"train": ["look"], "heldout": []}},
        provenance={"generator": "test"},
        episodes_per_shard=2,
    )
    return str(root), load_manifest(root), frames_by_key


def _stream(image_data, augment=None, seed=0, resample=False, batch=64):
    root, manifest, _ = image_data
    specs, norms = embodiments_and_normalizers([manifest], "mean_std", "min_max")
    return build_stream(
        [root],
        [manifest],
        [1.0],
        "weights",
        norms,
        ["cam_bot"],
        2,
        3,
        batch,
        1,
        seed=seed,
        resample=resample,
        cameras=CAMS,
        augment=augment,
    )


def test_images_round_trip_through_the_stream(image_data):
    _, manifest, frames_by_key = image_data
    batch = next(iter(_stream(image_data)))  # single pass, no shuffle: windows in episode order
    imgs = batch["obs"]["images"]
    assert set(imgs) == set(CAMS) and imgs["front"].dtype == torch.uint8
    n = imgs["front"].shape[0]
    assert n == manifest["num_frames"] and imgs["front"].shape[1:] == (2, 3, HW, HW)
    expected = []
    for key in sorted(frames_by_key, key=lambda k: int(k[-3:])):
        frames = frames_by_key[key]
        obs_idx = window_indices(0, len(frames["front"]), 2, 3)[0]  # (T, To)
        expected.append(frames["wrist"][obs_idx])  # (T, To, h, w, 3)
    got = imgs["wrist"].permute(0, 1, 3, 4, 2).numpy()  # (N, To, h, w, 3)
    assert sorted(map(bytes, got)) == sorted(map(bytes, np.concatenate(expected)))  # PNG is lossless


def test_augmentation_is_training_only_and_seeded(image_data):
    plain = next(iter(_stream(image_data)))["obs"]["images"]["front"]
    aug_cfg = {"default": AugmentConfig(crop_scale=0.6, brightness=0.4)}
    aug1 = next(iter(_stream(image_data, aug_cfg)))["obs"]["images"]["front"]
    aug2 = next(iter(_stream(image_data, aug_cfg)))["obs"]["images"]["front"]
    assert aug1.shape == plain.shape and aug1.dtype == torch.uint8
    assert not torch.equal(aug1, plain)
    torch.testing.assert_close(aug1, aug2, rtol=0, atol=0)  # same seed, same augmentation
    off = {"default": AugmentConfig(enabled=False)}
    torch.testing.assert_close(next(iter(_stream(image_data, off)))["obs"]["images"]["front"], plain)
    per_cam = {"default": AugmentConfig(enabled=False), "wrist": AugmentConfig(crop_scale=0.6)}
    mixed = next(iter(_stream(image_data, per_cam)))["obs"]["images"]
    assert torch.equal(mixed["front"], plain) and not torch.equal(
        mixed["wrist"], next(iter(_stream(image_data)))["obs"]["images"]["wrist"]
    )
    state_before = torch.random.get_rng_state()
    next(iter(_stream(image_data, aug_cfg)))
    assert torch.equal(torch.random.get_rng_state(), state_before)  # the global RNG is untouched


def test_missing_camera_is_an_error(image_data):
    root, manifest, _ = image_data
    specs, norms = embodiments_and_normalizers([manifest], "mean_std", "min_max")
    with pytest.raises(ValueError, match="no camera.*'side'"):
        build_stream(
            [root], [manifest], [1.0], "weights", norms, ["cam_bot"], 2, 3, 8, 1, seed=0, cameras=["side"]
        )


def test_policy_with_cameras_trains_predicts_and_reloads(image_data, tmp_path):
    _, manifest, _ = image_data
    specs, norms = embodiments_and_normalizers([manifest], "mean_std", "min_max")
    vision = VisionConfig(model="test_resnet", cameras=CAMS, image_size=HW)
    cfg = PolicyConfig(
        dit=DiTConfig(size="tiny"),
        obs_horizon=2,
        action_horizon=3,
        action_exec=2,
        num_inference_steps=3,
        vision=vision,
    )
    torch.manual_seed(0)
    policy = Policy(cfg, specs, norms)
    batch = next(iter(_stream(image_data, batch=8)))
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(3):
        loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.isfinite(loss)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.vision.parameters())
    obs = {"state": torch.zeros(2, 2, S), "images": {c: batch["obs"]["images"][c][:2] for c in CAMS}}
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    out = policy.predict_action_chunk(obs, ["look", "look"], generator=g1)
    assert out.shape == (2, 3, A)
    other = {**obs, "images": {c: 255 - x for c, x in obs["images"].items()}}
    assert not torch.equal(
        policy.predict_action_chunk(other, ["look"] * 2, generator=torch.Generator().manual_seed(0)), out
    )
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = Policy.from_pretrained(tmp_path / "ckpt")
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0, msg=k)  # exact: save -> load
    torch.testing.assert_close(
        # exact: save -> load, the same ops
        loaded.predict_action_chunk(obs, ["look", "look"], generator=g2), out, rtol=0, atol=0
    )
    with pytest.raises(ValueError, match="needs camera images"):
        loaded.predict_action_chunk({"state": obs["state"]}, ["look", "look"])
