"""Mixtures of embodiments: sampling ratios, padded batches, masked gradients, per-robot checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data_tools.shards import Episode, load_manifest, write_dataset
from dit_policy.config import DiTConfig, PolicyConfig
from dit_policy.data.mixture import build_stream, embodiments_and_normalizers, mixture_weights
from dit_policy.data.stream import make_loader
from dit_policy.models.policy import Policy

pytestmark = pytest.mark.usefixtures("one_thread")
ROBOTS = {"arm_a": (5, 3), "arm_b": (7, 2)}  # name -> (state_dim, action_dim)


def _dataset(root, name: str, episodes: int, seed: int):
    s_dim, a_dim = ROBOTS[name]
    rng = np.random.default_rng(seed)
    scale = 10.0 if name == "arm_a" else 0.1  # very different units per robot

    def eps():
        for i in range(episodes):
            t = int(rng.integers(6, 12))
            meta = {"dataset": name, "embodiment": name, "task": f"{name}-task", "fps": 10,
                    "instruction": f"move {name}", "segments": [{"start": 0, "end": t, "instruction": f"move {name}"}]}
            yield Episode(f"{name}__{i:03d}", meta, (rng.normal(size=(t, s_dim)) * scale).astype(np.float32),
                          (rng.uniform(-1, 1, size=(t, a_dim)) * scale).astype(np.float32))

    emb = {"name": name, "state_dim": s_dim, "action_dim": a_dim, "state_names": [f"s{i}" for i in range(s_dim)],
           "action_names": [f"a{i}" for i in range(a_dim)], "fps": 10, "action_space": "joint", "cameras": []}
    write_dataset(root / name, eps(), embodiment=emb, dataset_name=name, tasks=[f"{name}-task"],
                  instructions={f"{name}-task": {"train": [f"move {name}"], "heldout": []}},
                  provenance={"generator": "test"}, episodes_per_shard=4)
    return str(root / name)


@pytest.fixture(scope="module")
def two_robots(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    roots = [_dataset(root, "arm_a", 12, 0), _dataset(root, "arm_b", 6, 1)]
    manifests = [load_manifest(r) for r in roots]
    specs, norms = embodiments_and_normalizers(manifests, "mean_std", "min_max")
    return roots, manifests, specs, norms


def _stream(two_robots, weights, balance="weights", batch=32, seed=0):
    roots, manifests, specs, norms = two_robots
    return build_stream(roots, manifests, weights, balance, norms, [e["name"] for e in specs], 2, 4, batch,
                        200, seed=seed)


def _policy(two_robots, typ="dit"):
    _, _, specs, norms = two_robots
    torch.manual_seed(0)
    cfg = PolicyConfig(type=typ, dit=DiTConfig(size="tiny"), obs_horizon=2, action_horizon=4, action_exec=2,
                       num_inference_steps=3, mlp_hidden=32, mlp_layers=1)
    return Policy(cfg, specs, norms)


@pytest.mark.parametrize("weights", [[0.75, 0.25], [0.2, 0.8]])
def test_mixture_ratio_matches_weights(two_robots, weights):
    it = iter(_stream(two_robots, weights))
    ids = torch.cat([next(it)["embodiment_id"] for _ in range(150)])  # 4800 windows
    share_a = (ids == 0).float().mean().item()
    assert abs(share_a - weights[0]) < 0.03


def test_balance_by_size_uses_frame_counts(two_robots):
    _, manifests, _, _ = two_robots
    frames = [m["num_frames"] for m in manifests]
    probs = mixture_weights([1.0, 1.0], frames, "size")
    assert probs == pytest.approx([frames[0] / sum(frames), frames[1] / sum(frames)])
    it = iter(_stream(two_robots, [1.0, 1.0], balance="size"))
    ids = torch.cat([next(it)["embodiment_id"] for _ in range(150)])
    assert abs((ids == 0).float().mean().item() - probs[0]) < 0.03
    with pytest.raises(ValueError, match="positive sum"):
        mixture_weights([0.0, 0.0], frames, "weights")


def test_mixed_batch_is_padded_with_dim_masks(two_robots):
    batch = next(iter(_stream(two_robots, [0.5, 0.5])))
    assert batch["obs"]["state"].shape == (32, 2, 7) and batch["action"].shape == (32, 4, 3)
    a = batch["embodiment_id"] == 0
    assert a.any() and (~a).any()
    assert batch["action_dim_mask"][a].all() and not batch["action_dim_mask"][~a][:, 2].any()
    assert not batch["state_dim_mask"][a][:, 5:].any() and batch["state_dim_mask"][~a].all()
    assert (batch["action"][~a][..., 2] == 0).all() and (batch["obs"]["state"][a][..., 5:] == 0).all()


@pytest.mark.parametrize("typ", ["dit", "mlp_bc"])
def test_padded_dims_get_zero_gradient(two_robots, typ):
    policy = _policy(two_robots, typ)
    for p in policy.parameters():  # away from the zero init, so every path carries gradient
        p.data.add_(0.05 * torch.randn_like(p))
    batch = next(iter(_stream(two_robots, [0.5, 0.5])))
    batch["action"].requires_grad_(True)
    batch["obs"]["state"].requires_grad_(True)
    loss, metrics = policy(batch)
    loss.backward()
    pad_a = ~batch["action_dim_mask"][:, None, :].expand_as(batch["action"])
    pad_s = ~batch["state_dim_mask"][:, None, :].expand_as(batch["obs"]["state"])
    assert pad_a.any() and pad_s.any()
    assert (batch["action"].grad[pad_a] == 0).all() and (batch["obs"]["state"].grad[pad_s] == 0).all()
    valid = ~batch["action_is_pad"]  # (B, H)
    for k, (name, (_, a_dim)) in enumerate(ROBOTS.items()):  # every robot's real action dims reach the loss:
        rows = batch["embodiment_id"] == k  # dit through x_t = sqrt(abar_t) a + ..., mlp_bc as the target
        grad = batch["action"].grad[rows][valid[rows]][:, :a_dim]  # (n valid steps, A_k)
        assert grad.abs().sum() > 1e-3, (typ, name)  # measured 0.13-0.51
    assert batch["obs"]["state"].grad[~pad_s].abs().sum() > 0
    assert set(metrics) >= {"loss", "loss/arm_a", "loss/arm_b"}
    # and garbage in padded dims changes nothing (same noise draw)
    torch.manual_seed(1)
    ref, _ = policy({**batch, "action": batch["action"].detach()})
    garbage = batch["action"].detach().clone()
    garbage[pad_a] = 1e3
    torch.manual_seed(1)
    again, _ = policy({**batch, "action": garbage})
    torch.testing.assert_close(again, ref, rtol=0, atol=0)  # exact: padded dims are sliced off before any op


def test_mixed_checkpoint_predicts_in_each_robots_units(two_robots, tmp_path):
    _, manifests, specs, norms = two_robots
    policy = _policy(two_robots)
    for p in policy.parameters():
        p.data.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = Policy.from_pretrained(tmp_path / "ckpt")
    assert loaded.embodiment_names == ["arm_a", "arm_b"]
    for m in manifests:
        name = m["embodiment"]["name"]
        s_dim, a_dim = ROBOTS[name]
        assert loaded.normalizers[name].to_dict() == norms[name].to_dict()
        obs = {"state": torch.zeros(3, 2, s_dim)}
        g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
        out = loaded.predict_action_chunk(obs, [f"move {name}"] * 3, embodiment=name, generator=g1)
        ref = policy.predict_action_chunk(obs, [f"move {name}"] * 3, embodiment=name, generator=g2)
        assert out.shape == (3, 4, a_dim)
        torch.testing.assert_close(out, ref, rtol=0, atol=0)  # exact: save -> load, the same ops
        lo, hi = np.array(m["stats"]["action"]["min"]), np.array(m["stats"]["action"]["max"])
        assert (out.numpy() >= lo - 1e-4).all() and (out.numpy() <= hi + 1e-4).all()  # DDIM clips to [-1, 1]
    with pytest.raises(ValueError, match="expected .* for 'arm_b'"):
        loaded.predict_action_chunk({"state": torch.zeros(1, 2, 5)}, ["x"], embodiment="arm_b")
    with pytest.raises(ValueError, match="unknown embodiment"):
        loaded.select_embodiment("arm_c")


def test_source_with_only_unreadable_shards_is_an_error(two_robots, tmp_path):
    roots, manifests, specs, norms = two_robots
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(roots[1], broken)
    for shard in broken.glob("*.tar"):
        shard.write_bytes(b"\0garbage" * 100)
    stream = build_stream([roots[0], str(broken)], [manifests[0], load_manifest(broken)], [0.5, 0.5],
                          "weights", norms, [e["name"] for e in specs], 2, 4, 16, 50, seed=0)
    with pytest.raises(ValueError, match="no readable episode"):
        it = iter(make_loader(stream, 0))
        for _ in range(50):
            next(it)
