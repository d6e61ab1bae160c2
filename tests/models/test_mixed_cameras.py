"""Robots with different camera sets in one policy: padded cameras with presence masks in the batch, absent
cameras masked out of the policy (they change nothing), per-robot camera sets in the checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from data_tools.shards import Episode, load_manifest, write_dataset
from dit_policy.config import AugmentConfig, DiTConfig, PolicyConfig, load_config
from dit_policy.data.codecs import encode_frames, file_name
from dit_policy.data.mixture import build_stream, embodiments_and_normalizers, served_cameras
from dit_policy.data.stream import collate_windows
from dit_policy.models.policy import Policy
from dit_policy.models.vision import VisionConfig

pytestmark = pytest.mark.usefixtures("one_thread")
HW = 32
CAMS = ["front", "wrist"]  # the union: policy.vision.cameras
ROBOTS = {"two_cam": (4, 2, CAMS), "one_cam": (3, 3, ["front"]), "blind": (5, 2, [])}  # (S, A, cameras)


def _dataset(root, name: str, episodes: int, seed: int, size: int = HW) -> str:
    s_dim, a_dim, cams = ROBOTS[name]
    rng = np.random.default_rng(seed)

    def eps():
        for i in range(episodes):
            t = 5 + i
            text = f"move {name}"
            meta = {"dataset": name, "embodiment": name, "task": "t", "fps": 10, "instruction": text,
                    "segments": [{"start": 0, "end": t, "instruction": text}]}
            extras = {file_name(c, "png"): encode_frames(rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
                                                         "png") for c in cams}
            yield Episode(f"{name}__{i:03d}", meta, rng.normal(size=(t, s_dim)).astype(np.float32),
                          rng.uniform(-1, 1, size=(t, a_dim)).astype(np.float32), extras)

    emb = {"name": name, "state_dim": s_dim, "action_dim": a_dim, "state_names": [f"s{i}" for i in range(s_dim)],
           "action_names": [f"a{i}" for i in range(a_dim)], "fps": 10, "action_space": "joint",
           "cameras": [{"name": c, "height": size, "width": size, "codec": "png", "file": file_name(c, "png")}
                       for c in cams]}
    write_dataset(root / name, eps(), embodiment=emb, dataset_name=name, tasks=["t"],
                  instructions={"t": {"train": [f"move {name}"], "heldout": []}}, provenance={"generator": "test"},
                  episodes_per_shard=2)
    return str(root / name)


@pytest.fixture(scope="module")
def robots(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixcam")
    roots = [_dataset(root, name, 4, seed) for seed, name in enumerate(ROBOTS)]
    manifests = [load_manifest(r) for r in roots]
    specs, norms = embodiments_and_normalizers(manifests, "mean_std", "min_max")
    return roots, manifests, specs, norms


def _stream(robots, batch=24, augment=None):
    roots, manifests, specs, norms = robots
    return build_stream(roots, manifests, [1.0, 1.0, 1.0], "weights", norms, [e["name"] for e in specs], 2, 3,
                        batch, 50, seed=0, cameras=CAMS, augment=augment)


def _policy(robots, typ="dit") -> Policy:
    _, manifests, specs, norms = robots
    torch.manual_seed(0)
    cfg = PolicyConfig(type=typ, dit=DiTConfig(size="tiny"), obs_horizon=2, action_horizon=3, action_exec=2,
                       num_inference_steps=3, mlp_hidden=32, mlp_layers=1,
                       vision=VisionConfig(model="test_resnet", cameras=CAMS, image_size=HW))
    policy = Policy(cfg, specs, norms, embodiment_cameras=served_cameras(manifests, CAMS))
    for p in policy.parameters():  # away from the zero init, so every path carries signal
        p.data.add_(0.05 * torch.randn_like(p))
    return policy


def _mixed_batch(robots) -> dict:
    it = iter(_stream(robots))
    for _ in range(20):
        batch = next(it)
        if len(torch.unique(batch["embodiment_id"])) == 3:
            return batch
    raise AssertionError("no batch with all three robots")


def test_mixed_batch_pads_missing_cameras_with_a_mask(robots):
    batch = _mixed_batch(robots)
    ids = batch["embodiment_id"]  # 0 two_cam, 1 one_cam, 2 blind
    images, mask = batch["obs"]["images"], batch["obs"]["image_mask"]
    assert set(images) == set(mask) == set(CAMS)
    assert images["front"].shape == (24, 2, 3, HW, HW) and mask["front"].shape == (24,)
    assert mask["front"].dtype == torch.bool
    assert torch.equal(mask["front"], ids != 2) and torch.equal(mask["wrist"], ids == 0)
    for cam in CAMS:
        assert (images[cam][~mask[cam]] == 0).all() and images[cam][mask[cam]].float().std() > 10
    # augmentation (now applied to mixtures too) keeps the padding at zero
    aug = next(iter(_stream(robots, augment={"default": AugmentConfig(crop_scale=0.7, brightness=0.3)})))
    assert (aug["obs"]["images"]["wrist"][~aug["obs"]["image_mask"]["wrist"]] == 0).all()


def test_collate_without_any_camera_window():
    window = {"state": np.zeros((2, 5), np.float32), "obs_is_pad": np.zeros(2, bool),
              "action": np.zeros((3, 2), np.float32), "action_is_pad": np.zeros(3, bool), "instruction": "x",
              "task": "t", "embodiment": "blind"}
    batch = collate_windows([window, window], ["blind"], 5, 2, cameras=CAMS)
    assert batch["obs"]["images"] == {} and not any(m.any() for m in batch["obs"]["image_mask"].values())
    assert "images" not in collate_windows([window], ["blind"], 5, 2)["obs"]  # state-only: unchanged


def test_camera_sets_and_their_errors(robots, tmp_path):
    roots, manifests, specs, norms = robots
    assert served_cameras(manifests, CAMS) == {"two_cam": CAMS, "one_cam": ["front"], "blind": []}
    names = [e["name"] for e in specs]
    with pytest.raises(ValueError, match=r"no dataset of the mixture .* has camera\(s\) \['side'\]"):
        build_stream(roots, manifests, [1.0] * 3, "weights", norms, names, 2, 3, 8, 1, 0, cameras=["front", "side"])
    small = _dataset(tmp_path, "one_cam", 2, 5, size=16)
    with pytest.raises(ValueError, match="camera 'front' has frame sizes"):
        build_stream([roots[0], small], [manifests[0], load_manifest(small)], [1.0, 1.0], "weights", norms,
                     names[:2], 2, 3, 8, 1, 0, cameras=CAMS)
    cfg = PolicyConfig(dit=DiTConfig(size="tiny"), obs_horizon=2, action_horizon=3, action_exec=2,
                       vision=VisionConfig(model="test_resnet", cameras=["front"], image_size=HW))
    with pytest.raises(ValueError, match="'two_cam' has camera.*'wrist'.* not in policy.vision.cameras"):
        Policy(cfg, specs, norms, embodiment_cameras={"two_cam": CAMS})


def test_masked_encoder_matches_the_full_one_on_present_samples(robots):
    vision = _policy(robots).vision.eval()
    batch = _mixed_batch(robots)
    images, mask = batch["obs"]["images"], batch["obs"]["image_mask"]
    both = mask["wrist"]  # the two-camera robot's samples
    with torch.no_grad():
        full_tok, full_pool = vision({c: x[both] for c, x in images.items()})
        tok, pool, tok_mask = vision.masked(images, mask)
        all_tok, all_pool, all_mask = vision.masked(images, {c: torch.ones_like(m) for c, m in mask.items()})
        ref_tok, ref_pool = vision(images)
    torch.testing.assert_close(tok[both], full_tok, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(pool[both], full_pool, rtol=1e-5, atol=1e-6)
    assert tok_mask[both].all() and all_mask.all()
    torch.testing.assert_close(all_tok, ref_tok, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(all_pool, ref_pool, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("typ", ["dit", "mlp_bc"])
def test_mixed_cameras_train_and_absent_cameras_change_nothing(robots, typ):
    policy = _policy(robots, typ)
    batch = _mixed_batch(robots)
    mask = batch["obs"]["image_mask"]
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(3):
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.isfinite(loss) and {"loss/two_cam", "loss/one_cam", "loss/blind"} <= set(metrics)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.vision.backbones.parameters())

    noisy = {c: x.clone() for c, x in batch["obs"]["images"].items()}
    for cam in CAMS:  # garbage where the cameras are absent (the stream put zeros there)
        noisy[cam][~mask[cam]] = torch.randint(0, 256, noisy[cam][~mask[cam]].shape, dtype=torch.uint8)
    torch.manual_seed(3)
    ref, _ = policy(batch)
    torch.manual_seed(3)
    again, _ = policy({**batch, "obs": {**batch["obs"], "images": noisy}})
    torch.testing.assert_close(again, ref, rtol=0, atol=0)  # exact: absent cameras' pixels are never read

    # the absent cameras' tokens are masked out of the context; a robot without cameras pools to zero
    ids = batch["embodiment_id"]
    state = batch["obs"]["state"]
    ctx_mask = policy.encode(state, batch["instruction"], ids, None, noisy, mask).ctx_mask
    if typ == "dit":
        n_vis = policy.vision.num_tokens
        vis_mask = ctx_mask[:, -n_vis:].view(len(ids), 2, -1)  # (B, n_cam, To * P)
        assert torch.equal(vis_mask.all(-1), torch.stack([mask[c] for c in CAMS], 1))
        assert torch.equal(vis_mask.any(-1), vis_mask.all(-1))
    _, vis_pool, _ = policy.vision.masked(noisy, mask)
    assert (vis_pool[ids == 2] == 0).all() and (vis_pool[ids != 2].abs().sum(-1) > 0).all()


def test_each_robot_predicts_with_its_own_cameras_and_reloads(robots, tmp_path):
    policy = _policy(robots)
    b = 2

    def obs(name, cams):
        s = ROBOTS[name][0]
        g = torch.Generator().manual_seed(len(cams))
        return {"state": torch.zeros(b, 2, s),
                "images": {c: torch.randint(0, 256, (b, 2, 3, HW, HW), generator=g, dtype=torch.uint8) for c in cams}}

    def predict(p, name, o):
        return p.predict_action_chunk(o, ["go"] * b, embodiment=name, generator=torch.Generator().manual_seed(0))

    blind = predict(policy, "blind", {"state": torch.zeros(b, 2, 5)})
    torch.testing.assert_close(predict(policy, "blind", obs("blind", CAMS)), blind, rtol=0, atol=0)  # ignored
    one = predict(policy, "one_cam", obs("one_cam", ["front"]))
    with_wrist = obs("one_cam", ["front"])
    with_wrist["images"]["wrist"] = torch.full((b, 2, 3, HW, HW), 255, dtype=torch.uint8)
    # exact: a camera the robot lacks is never read
    torch.testing.assert_close(predict(policy, "one_cam", with_wrist), one, rtol=0, atol=0)
    two = predict(policy, "two_cam", obs("two_cam", CAMS))
    assert blind.shape == (b, 3, 2) and one.shape == (b, 3, 3) and two.shape == (b, 3, 2)
    with pytest.raises(ValueError, match=r"needs camera images \['wrist'\]"):
        predict(policy, "two_cam", obs("two_cam", ["front"]))

    policy.save_pretrained(tmp_path / "ckpt")
    meta = yaml.safe_load((tmp_path / "ckpt" / "config.yaml").read_text())
    assert {e["name"]: e["vision_cameras"] for e in meta["embodiments"]} == {
        "two_cam": CAMS, "one_cam": ["front"], "blind": []}
    loaded = Policy.from_pretrained(tmp_path / "ckpt")
    assert loaded.embodiment_cameras == policy.embodiment_cameras
    loaded.select_embodiment("one_cam")
    assert loaded.cameras == ["front"]  # what the eval runner renders for this robot
    # exact: save -> load, the same ops
    torch.testing.assert_close(predict(loaded, "one_cam", obs("one_cam", ["front"])), one, rtol=0, atol=0)
    torch.testing.assert_close(predict(loaded, "blind", {"state": torch.zeros(b, 2, 5)}), blind, rtol=0, atol=0)


def test_train_mixes_a_camera_robot_and_a_state_only_robot(robots, tmp_path):
    from dit_policy.training.checkpoint import latest_checkpoint
    from dit_policy.training.loop import train
    from tests.conftest import REPO

    roots = robots[0]
    cfg = load_config(REPO / "configs" / "debug.yaml", [
        f"run_root={tmp_path / 'runs'}", "name=mixcam", "data.generate.enabled=false",
        f"data.sources=[{{path: {roots[0]}, weight: 0.5}}, {{path: {roots[2]}, weight: 0.5}}]",
        "policy.vision.model=test_resnet", f"policy.vision.cameras=[{','.join(CAMS)}]",
        f"policy.vision.image_size={HW}", "policy.action_horizon=3", "policy.action_exec=2", "train.steps=2",
        "train.ckpt_every=2", "train.batch_size=8"])
    assert train(cfg)["end_step"] == 2
    policy = Policy.from_pretrained(latest_checkpoint(cfg.run_dir))
    assert policy.embodiment_cameras == {"two_cam": CAMS, "blind": []}
    assert policy.predict_action_chunk({"state": torch.zeros(1, 2, 5)}, ["go"], embodiment="blind").shape == (1, 3, 2)
