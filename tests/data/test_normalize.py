"""Tests of dit_policy.data.normalize: affine modes, round trips, zero-spread dims, persistence."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from data_tools.shards import compute_stats
from dit_policy.config import NORM_MODES
from dit_policy.data.normalize import STAT_KEYS, FieldNorm, Normalizer


def _data(seed: int = 0, n: int = 400) -> np.ndarray:
    """[n, 4] float32: dims with different offsets/spreads, the last one constant (zero spread)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)) * np.array([1.0, 10.0, 0.01, 0.0]) + np.array([0.5, -3.0, 7.0, 2.5])
    return x.astype(np.float32)


def _normalizer(
    state: np.ndarray, action: np.ndarray, state_mode: str = "mean_std", action_mode: str = "min_max"
) -> Normalizer:
    stats = {"state": compute_stats([state]), "action": compute_stats([action])}
    return Normalizer("robot", stats, state_mode, action_mode)


@pytest.mark.parametrize("mode", NORM_MODES)
def test_round_trip_numpy_and_torch(mode: str) -> None:
    x = _data()
    norm = FieldNorm.from_stats(compute_stats([x]), mode)
    if norm.clip:  # quantile clips outliers: the round trip is the identity inside the clip range only
        lo = norm.offset - norm.clip * norm.scale
        hi = norm.offset + norm.clip * norm.scale
        x = np.clip(x, lo, hi)
    y = norm.normalize(x)
    assert y.shape == x.shape and np.isfinite(y).all()
    np.testing.assert_allclose(norm.unnormalize(y), x, rtol=1e-5, atol=1e-5)

    xt = torch.from_numpy(x)
    yt = norm.normalize(xt)
    assert isinstance(yt, torch.Tensor) and yt.dtype == torch.float32
    np.testing.assert_allclose(yt.numpy(), y, rtol=1e-5, atol=1e-5)  # numpy and torch paths agree
    back = norm.unnormalize(yt)
    assert isinstance(back, torch.Tensor)
    torch.testing.assert_close(back, xt, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", NORM_MODES)
def test_batched_shapes(mode: str) -> None:
    x = _data()
    norm = FieldNorm.from_stats(compute_stats([x]), mode)
    xb = x[:24].reshape(3, 2, 4, 4)  # any leading dims broadcast against [D]
    np.testing.assert_allclose(norm.normalize(xb), norm.normalize(x[:24]).reshape(3, 2, 4, 4), rtol=1e-6)
    assert norm.normalize(torch.from_numpy(xb)).shape == (3, 2, 4, 4)


@pytest.mark.parametrize("mode", NORM_MODES)
def test_zero_spread_dims_are_only_shifted(mode: str) -> None:
    x = _data()  # dim 3 is constant 2.5
    stats = compute_stats([x])
    assert stats["std"][3] == 0.0 and stats["max"][3] == stats["min"][3]
    norm = FieldNorm.from_stats(stats, mode)
    assert norm.scale[3] == 1.0
    probe = np.array([[0.0, 0.0, 7.0, 2.5], [0.0, 0.0, 7.0, 3.5]], dtype=np.float32)
    y = norm.normalize(probe)
    assert np.isfinite(y).all()
    offset = 0.0 if mode == "identity" else 2.5
    np.testing.assert_allclose(y[:, 3], probe[:, 3] - offset, atol=1e-6)
    np.testing.assert_allclose(norm.unnormalize(y)[:, 3], probe[:, 3], atol=1e-6)


def test_min_max_maps_data_range_to_unit_interval() -> None:
    x = _data()[:, :3]
    norm = FieldNorm.from_stats(compute_stats([x]), "min_max")
    y = norm.normalize(x)
    np.testing.assert_allclose(y.min(0), -1.0, atol=1e-5)
    np.testing.assert_allclose(y.max(0), 1.0, atol=1e-5)
    np.testing.assert_allclose(norm.normalize(x[x[:, 0].argmin()])[0], -1.0, atol=1e-5)
    ends = torch.tensor([[-1.0] * 3, [1.0] * 3])
    torch.testing.assert_close(
        norm.unnormalize(ends), torch.from_numpy(np.stack([x.min(0), x.max(0)])), rtol=1e-5, atol=1e-5
    )


def test_mean_std_standardizes() -> None:
    x = _data()[:, :3]
    y = FieldNorm.from_stats(compute_stats([x]), "mean_std").normalize(x)
    np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(y.std(0), 1.0, atol=1e-4)


def test_quantile_clips_outliers() -> None:
    x = _data()[:, :3]
    stats = compute_stats([x])
    norm = FieldNorm.from_stats(stats, "quantile")
    assert norm.clip == 1.5
    q = np.stack([stats["q01"], stats["q99"]]).astype(np.float32)
    np.testing.assert_allclose(norm.normalize(q), [[-1.0] * 3, [1.0] * 3], atol=1e-4)  # float32 offsets
    far = np.array([stats["q99"]], dtype=np.float32) * 1000 + 1e4
    np.testing.assert_array_equal(norm.normalize(far), 1.5)
    np.testing.assert_array_equal(norm.normalize(torch.from_numpy(-far)).numpy(), -1.5)


def test_identity_and_unknown_mode() -> None:
    x = _data()
    np.testing.assert_array_equal(FieldNorm.from_stats(compute_stats([x]), "identity").normalize(x), x)
    with pytest.raises(ValueError, match="zscore"):
        FieldNorm.from_stats(compute_stats([x]), "zscore")


def test_normalizer_fields_and_missing_stats() -> None:
    s, a = _data(0), _data(1)[:, :2]
    norm = _normalizer(s, a, "mean_std", "min_max")
    assert norm.state.mode == "mean_std" and norm.action.mode == "min_max"
    np.testing.assert_allclose(norm.action.normalize(a).max(0), 1.0, atol=1e-5)
    stats = {"state": compute_stats([s]), "action": compute_stats([a])}
    del stats["action"]["q99"]
    with pytest.raises(ValueError, match=r"robot.*action.*q99"):
        Normalizer("robot", stats, "mean_std", "min_max")


def test_to_dict_from_dict_and_save_load(tmp_path: Path) -> None:
    norm = _normalizer(_data(0), _data(1)[:, :2], "quantile", "min_max")
    back = Normalizer.from_dict(norm.to_dict())
    path = tmp_path / "normalization.json"
    norm.save(path)
    loaded = Normalizer.load(path)
    for other in (back, loaded):
        assert other.to_dict() == norm.to_dict()
        assert (other.embodiment, other.state_mode, other.action_mode) == ("robot", "quantile", "min_max")
        assert other.differs_from(norm) == []
        for field in ("state", "action"):
            a, b = getattr(norm, field), getattr(other, field)
            np.testing.assert_array_equal(a.offset, b.offset)
            np.testing.assert_array_equal(a.scale, b.scale)
            assert a.clip == b.clip


def test_from_dict_and_load_errors(tmp_path: Path) -> None:
    d = _normalizer(_data(0), _data(1)).to_dict()
    del d["action_mode"]
    with pytest.raises(ValueError, match="action_mode"):
        Normalizer.from_dict(d)
    bad = tmp_path / "normalization.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="normalization.json"):
        Normalizer.load(bad)


def test_differs_from_lists_differing_stats() -> None:
    s, a = _data(0), _data(1)[:, :2]
    norm = _normalizer(s, a)
    d = copy.deepcopy(norm.to_dict())  # to_dict shares the stats lists with the normalizer
    d["stats"]["state"]["mean"][0] += 1.0
    d["stats"]["action"]["max"][1] *= 2.0
    d["stats"]["action"]["min"][0] *= 1.0 + 1e-6  # within rtol: not reported
    other = Normalizer.from_dict(d)
    assert norm.differs_from(other) == ["state.mean", "action.max"]
    assert other.differs_from(norm) == ["state.mean", "action.max"]
    assert norm.differs_from(_normalizer(s, a)) == []
    wider = _normalizer(s, _data(1)[:, :3])  # different action dim: every action stat differs
    assert norm.differs_from(wider) == [f"action.{k}" for k in STAT_KEYS]
    with pytest.warns(UserWarning, match=r"state\.mean, action\.max"):
        norm.warn_if_differs(other, "the dataset")


def _stats(x: np.ndarray) -> dict:
    return {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0),
            "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0)}


def test_pooled_stats_of_two_datasets_are_those_of_their_union():
    from dit_policy.data.mixture import embodiments_and_normalizers
    from dit_policy.data.normalize import pooled_stats

    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 1.0, (300, 3)) * [1.0, 1.0, 0.0]  # a dim constant in one dataset (an absent object)
    b = rng.normal(2.0, 0.5, (100, 3))
    both = np.concatenate([a, b])
    pooled = pooled_stats([{"state": _stats(a), "action": _stats(a)}, {"state": _stats(b), "action": _stats(b)}],
                          [len(a), len(b)])
    for k in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(pooled["state"][k], _stats(both)[k], rtol=1e-9, atol=1e-9)
    assert np.all(np.asarray(pooled["state"]["q01"]) <= _stats(both)["q01"] + 1e-12)  # a bound on the quantiles
    assert np.all(np.asarray(pooled["state"]["q99"]) >= _stats(both)["q99"] - 1e-12)
    emb = {"name": "r", "state_dim": 3, "action_dim": 3}
    manifests = [{"embodiment": emb, "num_frames": len(x), "stats": {"state": _stats(x), "action": _stats(x)}}
                 for x in (a, b)]
    _, norms = embodiments_and_normalizers(manifests, "mean_std", "mean_std")
    np.testing.assert_allclose(norms["r"].state.offset, both.mean(0), rtol=1e-5, atol=1e-6)  # one normalizer
    with pytest.raises(ValueError, match="frame count"):
        pooled_stats([manifests[0]["stats"]], [0])
