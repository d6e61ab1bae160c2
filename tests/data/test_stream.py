"""Tests of the episode stream: window cutting, shard round trip, determinism, rank/worker splits, corruption."""

from __future__ import annotations

import io
import json
import tarfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

import dit_policy.data.stream as stream_mod
from data_tools.shards import Episode, load_manifest, write_dataset
from dit_policy.data.normalize import Normalizer
from dit_policy.data.stream import EpisodeWindowStream, decode_episode, make_loader, shard_urls
from dit_policy.data.windows import cut_windows, segment_windows, window_indices

S, A = 3, 2
TO, H = 2, 3
EMB = {"name": "toy", "state_dim": S, "action_dim": A}


# ---- windows ---------------------------------------------------------------------------------------------


def test_window_indices_at_episode_edges() -> None:
    obs_idx, obs_pad, act_idx, act_pad = window_indices(0, 5, obs_horizon=2, action_horizon=3)
    np.testing.assert_array_equal(obs_idx, [[0, 0], [0, 1], [1, 2], [2, 3], [3, 4]])
    np.testing.assert_array_equal(obs_pad, [[1, 0], [0, 0], [0, 0], [0, 0], [0, 0]])
    np.testing.assert_array_equal(act_idx, [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 4], [4, 4, 4]])
    np.testing.assert_array_equal(act_pad, [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 1], [0, 1, 1]])
    assert obs_pad.dtype == bool and act_pad.dtype == bool


def test_window_indices_inner_segment() -> None:
    # a segment [2, 4) of a longer episode: obs history reaches back before the segment (clamped only at
    # the episode start), actions are clamped at the segment end
    obs_idx, obs_pad, act_idx, act_pad = window_indices(2, 4, obs_horizon=3, action_horizon=3)
    np.testing.assert_array_equal(obs_idx, [[0, 1, 2], [1, 2, 3]])
    assert not obs_pad.any()
    np.testing.assert_array_equal(act_idx, [[2, 3, 3], [3, 3, 3]])
    np.testing.assert_array_equal(act_pad, [[0, 0, 1], [0, 1, 1]])


def _toy_episode(length: int, segments: list[dict] | None = None) -> dict:
    t = np.arange(length, dtype=np.float32)
    state = np.stack([t, 10 + t, 100 + t], 1)  # state[t] = [t, 10+t, 100+t]
    action = np.stack([-t, 0.5 * t], 1)  # action[t] = [-t, t/2]
    meta = {
        "embodiment": "toy",
        "task": "t",
        "segments": segments or [{"start": 0, "end": length, "instruction": "go"}],
    }
    return {"state": state, "action": action, "meta": meta}


def test_cut_windows_hand_computed() -> None:
    ep = _toy_episode(5)
    wins = list(cut_windows(ep, obs_horizon=2, action_horizon=3))
    assert len(wins) == 5
    first, last = wins[0], wins[4]
    np.testing.assert_array_equal(first["state"], [[0, 10, 100], [0, 10, 100]])  # frame 0 repeated
    np.testing.assert_array_equal(first["obs_is_pad"], [True, False])
    np.testing.assert_array_equal(first["action"], [[0, 0], [-1, 0.5], [-2, 1]])
    np.testing.assert_array_equal(first["action_is_pad"], [False, False, False])
    np.testing.assert_array_equal(wins[1]["state"], [[0, 10, 100], [1, 11, 101]])
    np.testing.assert_array_equal(wins[1]["obs_is_pad"], [False, False])
    np.testing.assert_array_equal(wins[3]["action"], [[-3, 1.5], [-4, 2], [-4, 2]])  # last action repeated
    np.testing.assert_array_equal(wins[3]["action_is_pad"], [False, False, True])
    np.testing.assert_array_equal(last["state"], [[3, 13, 103], [4, 14, 104]])
    np.testing.assert_array_equal(last["action"], [[-4, 2], [-4, 2], [-4, 2]])
    np.testing.assert_array_equal(last["action_is_pad"], [False, True, True])
    for w in wins:
        assert w["instruction"] == "go" and w["task"] == "t" and w["embodiment"] == "toy"
        assert w["state"].shape == (2, 3) and w["action"].shape == (3, 2)


def test_segment_start_windows_are_cut_start_weight_times() -> None:
    """start_weight w: each segment's first H windows come w times (equal copies, own dicts), the rest once."""
    segments = [{"start": 0, "end": 5, "instruction": "open"}, {"start": 5, "end": 7, "instruction": "close"}]
    ep = _toy_episode(7, segments)
    once = list(cut_windows(ep, obs_horizon=2, action_horizon=3))
    thrice = list(cut_windows(ep, obs_horizon=2, action_horizon=3, start_weight=3))
    assert len(thrice) == segment_windows(5, 3, 3) + segment_windows(2, 3, 3) == (5 + 2 * 3) + (2 + 2 * 2)
    steps = [int(w["key"].rsplit(":", 1)[1]) for w in thrice]
    assert steps == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 4, 5, 5, 5, 6, 6, 6]
    by_step = {int(w["key"].rsplit(":", 1)[1]): w for w in once}
    for w, t in zip(thrice, steps):
        np.testing.assert_array_equal(w["state"], by_step[t]["state"])
        np.testing.assert_array_equal(w["action"], by_step[t]["action"])
    assert thrice[0] is not thrice[1]
    with pytest.raises(ValueError, match="start_weight must be >= 1"):
        list(cut_windows(ep, 2, 3, start_weight=0))


def test_cut_windows_multi_segment() -> None:
    segments = [
        {"start": 0, "end": 3, "instruction": "open"},
        {"start": 3, "end": 3, "instruction": "empty"},  # no frames: no windows
        {"start": 3, "end": 6, "instruction": "close"},
    ]
    wins = list(cut_windows(_toy_episode(6, segments), obs_horizon=2, action_horizon=3))
    assert [w["instruction"] for w in wins] == ["open"] * 3 + ["close"] * 3
    # the last window of "open" never runs into "close": actions clamp at step 2
    np.testing.assert_array_equal(wins[2]["action"], [[-2, 1], [-2, 1], [-2, 1]])
    np.testing.assert_array_equal(wins[2]["action_is_pad"], [False, True, True])
    np.testing.assert_array_equal(wins[1]["action"], [[-1, 0.5], [-2, 1], [-2, 1]])
    np.testing.assert_array_equal(wins[1]["action_is_pad"], [False, False, True])
    # the first window of "close" starts at step 3 with real history from step 2
    np.testing.assert_array_equal(wins[3]["state"], [[2, 12, 102], [3, 13, 103]])
    np.testing.assert_array_equal(wins[3]["obs_is_pad"], [False, False])
    np.testing.assert_array_equal(wins[3]["action"], [[-3, 1.5], [-4, 2], [-5, 2.5]])
    np.testing.assert_array_equal(wins[5]["action"], [[-5, 2.5]] * 3)
    np.testing.assert_array_equal(wins[5]["action_is_pad"], [False, True, True])


# ---- synthetic shards ------------------------------------------------------------------------------------


def _episodes(n: int) -> dict[str, dict]:
    """n episodes with distinct lengths, values and instructions, keyed by episode key."""
    rng = np.random.default_rng(0)
    out = {}
    for i in range(n):
        length = 4 + i
        out[f"ep{i:03d}"] = {
            "state": (rng.normal(size=(length, S)) * [1, 5, 0.1] + [0, 3, -2]).astype(np.float32),
            "action": rng.uniform(-2, 2, size=(length, A)).astype(np.float32),
            "instruction": f"do thing {i}",
            "task": f"task{i % 2}",
        }
    return out


def _write(root: Path, episodes: dict[str, dict], per_shard: int) -> dict:
    def gen():
        for key, ep in episodes.items():
            T = len(ep["state"])
            meta = {
                "dataset": "toy",
                "embodiment": "toy",
                "task": ep["task"],
                "instruction": ep["instruction"],
                "segments": [{"start": 0, "end": T, "instruction": ep["instruction"]}],
                "fps": 10,
            }
            yield Episode(key, meta, ep["state"], ep["action"])

    return write_dataset(
        root,
        gen(),
        embodiment=EMB,
        dataset_name="toy",
        tasks=["task0", "task1"],
        instructions={"task0": {"train": ["a"]}, "task1": {"train": ["b"]}},
        provenance={},
        episodes_per_shard=per_shard,
    )


def _stream(root: Path, batch_size: int = 4, **kw) -> EpisodeWindowStream:
    manifest = load_manifest(root)
    norm = Normalizer("toy", manifest["stats"], "mean_std", "min_max")
    kw = {"shuffle_buffer": 1, "resample": False, **kw}
    return EpisodeWindowStream(shard_urls(root, manifest), norm, S, A, TO, H, batch_size, **kw)


def _windows(batches: list[dict]) -> list[dict]:
    """Un-collate batches into per-window dicts, in stream order."""
    out = []
    for b in batches:
        for i in range(len(b["instruction"])):
            out.append(
                {
                    "instruction": b["instruction"][i],
                    "task": b["task"][i],
                    "state": b["obs"]["state"][i].numpy(),
                    "action": b["action"][i].numpy(),
                    "obs_is_pad": b["obs_is_pad"][i].numpy(),
                    "action_is_pad": b["action_is_pad"][i].numpy(),
                }
            )
    return out


def _episode_counts(batches: list[dict]) -> Counter:
    return Counter(i for b in batches for i in b["instruction"])


def _by_instruction(episodes: dict[str, dict]) -> dict[str, dict]:
    return {ep["instruction"]: ep for ep in episodes.values()}


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("toy") / "ds"
    _write(root, _episodes(6), per_shard=3)
    return root


def test_round_trip_through_stream(toy_root: Path) -> None:
    episodes = _episodes(6)
    stream = _stream(toy_root, batch_size=4)
    batches = list(stream)
    total = sum(len(ep["state"]) for ep in episodes.values())
    assert sum(len(b["instruction"]) for b in batches) == total
    for b in batches[:-1]:
        n = len(b["instruction"])
        assert n == 4
    for b in batches:
        n = len(b["instruction"])
        assert b["obs"]["state"].shape == (n, TO, S) and b["obs"]["state"].dtype == torch.float32
        assert b["action"].shape == (n, H, A) and b["action"].dtype == torch.float32
        assert b["obs_is_pad"].shape == (n, TO) and b["obs_is_pad"].dtype == torch.bool
        assert b["action_is_pad"].shape == (n, H) and b["action_is_pad"].dtype == torch.bool
        assert b["embodiment_id"].dtype == torch.long and (b["embodiment_id"] == 0).all()
        assert int(b["corrupt"]) == 0

    norm = stream.normalizer
    src = _by_instruction(episodes)
    seen = Counter()
    for w in _windows(batches):
        ep = src[w["instruction"]]
        t = seen[w["instruction"]]  # no shuffling: an episode's windows arrive in time order
        seen[w["instruction"]] += 1
        T = len(ep["state"])
        obs_idx = [max(t - TO + 1 + j, 0) for j in range(TO)]
        act_idx = [min(t + j, T - 1) for j in range(H)]
        np.testing.assert_array_equal(w["state"], norm.state.normalize(ep["state"])[obs_idx])
        np.testing.assert_array_equal(w["action"], norm.action.normalize(ep["action"])[act_idx])
        np.testing.assert_array_equal(w["obs_is_pad"], [t - TO + 1 + j < 0 for j in range(TO)])
        np.testing.assert_array_equal(w["action_is_pad"], [t + j >= T for j in range(H)])
        assert w["task"] == ep["task"]
    assert seen == Counter({ep["instruction"]: len(ep["state"]) for ep in episodes.values()})


def test_stream_normalizes(toy_root: Path) -> None:
    windows = _windows(list(_stream(toy_root, batch_size=64)))
    actions = np.stack([w["action"] for w in windows])
    np.testing.assert_allclose(actions.min(axis=(0, 1)), -1.0, atol=1e-5)  # min_max of the whole dataset
    np.testing.assert_allclose(actions.max(axis=(0, 1)), 1.0, atol=1e-5)


def _first_batches(stream: EpisodeWindowStream, n: int = 2) -> list[dict]:
    it = iter(stream)
    return [next(it) for _ in range(n)]


def test_shuffled_stream_is_deterministic(toy_root: Path) -> None:
    a = _first_batches(_stream(toy_root, batch_size=8, shuffle_buffer=32, resample=True, seed=3))
    b = _first_batches(_stream(toy_root, batch_size=8, shuffle_buffer=32, resample=True, seed=3))
    c = _first_batches(_stream(toy_root, batch_size=8, shuffle_buffer=32, resample=True, seed=4))
    for x, y in zip(a, b):
        assert x["instruction"] == y["instruction"]
        # exact: the same seed, the same windows
        torch.testing.assert_close(x["obs"]["state"], y["obs"]["state"], rtol=0, atol=0)
        torch.testing.assert_close(x["action"], y["action"], rtol=0, atol=0)
    assert not torch.equal(a[0]["obs"]["state"], c[0]["obs"]["state"])
    # shuffling mixes episodes (unshuffled, the first 8 windows come from two episodes)
    assert len(set(a[0]["instruction"])) > 2


def test_resample_repeats_forever(toy_root: Path) -> None:
    total = sum(len(ep["state"]) for ep in _episodes(6).values())
    batches = _first_batches(_stream(toy_root, batch_size=16, resample=True), n=3 * total // 16 + 1)
    counts = _episode_counts(batches)
    assert set(counts) == {ep["instruction"] for ep in _episodes(6).values()}
    assert all(len(b["instruction"]) == 16 for b in batches)


def _rank_episodes(root: Path, monkeypatch, world: int = 2) -> list[Counter]:
    out = []
    for rank in range(world):
        monkeypatch.setattr(stream_mod, "_rank_world", lambda rank=rank: (rank, world))
        out.append(_episode_counts(list(_stream(root, batch_size=5))))
    return out


@pytest.mark.parametrize("per_shard, n_shards", [(2, 4), (6, 1)], ids=["shard-split", "sample-split"])
def test_ranks_see_disjoint_episodes(tmp_path: Path, monkeypatch, per_shard: int, n_shards: int) -> None:
    episodes = _episodes(8 if n_shards == 4 else 6)
    manifest = _write(tmp_path / "ds", episodes, per_shard=per_shard)
    assert len(manifest["shards"]) == n_shards
    r0, r1 = _rank_episodes(tmp_path / "ds", monkeypatch)
    assert r0 and r1
    assert not set(r0) & set(r1)
    assert set(r0) | set(r1) == {ep["instruction"] for ep in episodes.values()}
    # every episode a rank gets arrives whole
    lengths = {ep["instruction"]: len(ep["state"]) for ep in episodes.values()}
    assert all(n == lengths[i] for r in (r0, r1) for i, n in r.items())
    if n_shards == 4:  # shard-level split: each rank holds whole shards (2 episodes each)
        assert len(r0) == len(r1) == 4
    else:  # sample-level fallback: alternate episodes of the one shard
        assert len(r0) == len(r1) == 3


@pytest.mark.parametrize("per_shard", [3, 6], ids=["2-shards", "1-shard"])
def test_loader_with_two_workers(tmp_path: Path, per_shard: int) -> None:
    episodes = _episodes(6)
    _write(tmp_path / "ds", episodes, per_shard=per_shard)
    loader = make_loader(_stream(tmp_path / "ds", batch_size=4), num_workers=2, seed=0)
    batches = list(loader)
    del loader
    assert batches
    for b in batches:
        n = len(b["instruction"])
        assert b["obs"]["state"].shape == (n, TO, S) and b["action"].shape == (n, H, A)
        assert b["obs_is_pad"].dtype == torch.bool and b["action_is_pad"].dtype == torch.bool
    # the two workers split the data: every episode exactly once, whole
    assert _episode_counts(batches) == Counter(
        {ep["instruction"]: len(ep["state"]) for ep in episodes.values()}
    )


def _rewrite_member(shard: Path, name: str, data: bytes | None) -> None:
    """Rewrite a tar shard with member `name` replaced by `data` (None = dropped)."""
    with tarfile.open(shard) as tf:
        members = [(m, tf.extractfile(m).read()) for m in tf if m.isfile()]
    assert name in [m.name for m, _ in members]
    with tarfile.open(shard, "w", format=tarfile.PAX_FORMAT) as tf:
        for member, content in members:
            if member.name == name:
                if data is None:
                    continue
                content = data
            info = tarfile.TarInfo(member.name)
            info.size = len(content)
            tf.addfile(info, io.BytesIO(content))


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


@pytest.mark.parametrize(
    "member, data",
    [
        ("ep001.state.npy", b"\x93NUMPY garbage garbage garbage" * 7),
        ("ep001.state.npy", _npy(np.zeros((5, S + 1), np.float32))),  # wrong state dim
        ("ep001.action.npy", _npy(np.full((5, A), np.nan, np.float32))),  # non-finite
        ("ep001.meta.json", b"{not json"),
        ("ep001.action.npy", None),  # missing file
    ],
    ids=["garbage", "wrong-dim", "nan", "bad-meta", "missing"],
)
def test_corrupt_sample_is_skipped_and_counted(tmp_path: Path, member: str, data: bytes | None) -> None:
    episodes = _episodes(6)
    _write(tmp_path / "ds", episodes, per_shard=3)
    _rewrite_member(tmp_path / "ds" / "shard-000000.tar", member, data)
    batches = list(_stream(tmp_path / "ds", batch_size=4))
    expected = {ep["instruction"]: len(ep["state"]) for k, ep in episodes.items() if k != "ep001"}
    assert _episode_counts(batches) == Counter(expected)
    corrupt = [int(b["corrupt"]) for b in batches]
    assert max(corrupt) == 1 and corrupt[-1] == 1
    assert corrupt == sorted(corrupt)  # a running count


def _truncate_at_member(shard: Path) -> None:
    """Cut the tar right before the header of the second sample's first member (a tar block boundary)."""
    with tarfile.open(shard) as tf:
        offset = next(m.offset for m in tf if m.name.startswith("ep001."))
    shard.write_bytes(shard.read_bytes()[:offset])


def _truncate_half(shard: Path) -> None:
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2 + 100])


@pytest.mark.parametrize("truncate", [_truncate_half, _truncate_at_member], ids=["mid-data", "at-member"])
def test_truncated_shard_is_skipped_and_counted(tmp_path: Path, truncate) -> None:
    episodes = _episodes(6)
    manifest = _write(tmp_path / "ds", episodes, per_shard=3)
    truncate(tmp_path / "ds" / manifest["shards"][0]["path"])
    stream = _stream(tmp_path / "ds", batch_size=4)
    batches = list(stream)
    second = {
        ep["instruction"]: len(ep["state"]) for k, ep in episodes.items() if k in ("ep003", "ep004", "ep005")
    }
    assert _episode_counts(batches) == Counter(second)
    assert stream.corrupt == 1
    assert int(batches[-1]["corrupt"]) == 1


def test_truncated_shard_is_counted_every_epoch(tmp_path: Path) -> None:
    manifest = _write(tmp_path / "ds", _episodes(4), per_shard=2)
    _truncate_half(tmp_path / "ds" / manifest["shards"][0]["path"])
    # one shard of two lost is 1 corrupt record per 3 read, over the default ceiling: this test counts
    stream = _stream(tmp_path / "ds", batch_size=4, resample=True, max_corrupt_fraction=1.0)
    batches = _first_batches(stream, n=12)  # the intact shard holds 13 windows: 3 whole epochs and more
    assert {i for b in batches for i in b["instruction"]} == {"do thing 2", "do thing 3"}
    assert int(batches[-1]["corrupt"]) >= 3


def test_shard_urls(toy_root: Path, tmp_path: Path) -> None:
    manifest = load_manifest(toy_root)
    urls = shard_urls(toy_root, manifest)
    assert urls == [str(toy_root / s["path"]) for s in manifest["shards"]]
    bad = json.loads(json.dumps(manifest))
    bad["shards"].append({"path": "shard-000009.tar", "episodes": 1, "frames": 4})
    with pytest.raises(FileNotFoundError, match="shard-000009.tar"):
        shard_urls(toy_root, bad)


def test_empty_shard_list() -> None:
    norm = Normalizer(
        "toy",
        {
            f: {k: [0.0] * d for k in ("mean", "std", "min", "max", "q01", "q99")}
            for f, d in (("state", S), ("action", A))
        },
        "mean_std",
        "min_max",
    )
    with pytest.raises(ValueError, match="empty shard list"):
        EpisodeWindowStream([], norm, S, A, TO, H, 4)


def test_decode_episode_defaults_to_one_segment() -> None:
    state, action = np.ones((4, S), np.float32), np.zeros((4, A), np.float32)
    sample = {
        "__key__": "k",
        "meta.json": json.dumps({"instruction": "hi", "embodiment": "toy"}).encode(),
        "state.npy": _npy(state),
        "action.npy": _npy(action),
    }
    ep = decode_episode(sample, S, A)
    assert ep["meta"]["segments"] == [{"start": 0, "end": 4, "instruction": "hi"}]
    np.testing.assert_array_equal(ep["state"], state)
    with pytest.raises(ValueError, match=r"sample k: action shape"):
        decode_episode({**sample, "action.npy": _npy(np.zeros((3, A), np.float32))}, S, A)


def test_debug_dataset_streams(debug_data: Path) -> None:
    manifest = load_manifest(debug_data)
    emb = manifest["embodiment"]
    norm = Normalizer(emb["name"], manifest["stats"], "mean_std", "min_max")
    stream = EpisodeWindowStream(
        shard_urls(debug_data, manifest),
        norm,
        emb["state_dim"],
        emb["action_dim"],
        2,
        8,
        32,
        shuffle_buffer=1,
        resample=False,
    )
    batches = list(stream)
    assert sum(len(b["instruction"]) for b in batches) == manifest["num_frames"]
    assert len(_episode_counts(batches)) >= 1
    assert batches[0]["obs"]["state"].shape == (32, 2, emb["state_dim"])
    assert batches[0]["action"].shape == (32, 8, emb["action_dim"])
    assert all(int(b["corrupt"]) == 0 for b in batches)


@pytest.mark.parametrize("order", ["part", "global"])
def test_past_max_corrupt_fraction_the_stream_stops_and_names_the_shards(tmp_path: Path, order: str) -> None:
    """30 episodes in 3 shards; 9 corrupt ones in shards 0 and 2: 30% in all, at most 9/20 of any 20 or more
    records read, so a 0.25 ceiling stops the stream (where depends on the shard order) and 0.5 never does."""
    from dit_policy.errors import CorruptDataError

    episodes = _episodes(30)
    _write(tmp_path / "ds", episodes, per_shard=10)
    for shard, eps in (("shard-000000.tar", range(0, 5)), ("shard-000002.tar", range(20, 24))):
        for i in eps:
            _rewrite_member(tmp_path / "ds" / shard, f"ep{i:03d}.state.npy", b"garbage")
    with pytest.raises(CorruptDataError, match=r"^\d+ of \d+ records read from .*ds are corrupt, more than "
                                               r"data.max_corrupt_fraction=0.25; corrupt shards: "
                                               r"shard-00000[02].tar \([1-5]\)"):
        list(_stream(tmp_path / "ds", max_corrupt_fraction=0.25, order=order))
    batches = list(_stream(tmp_path / "ds", max_corrupt_fraction=0.5, order=order))
    assert len(_episode_counts(batches)) == 21 and int(batches[-1]["corrupt"]) == 9  # 21 intact episodes
    with pytest.raises(ValueError, match=r"max_corrupt_fraction must be in \[0, 1\]"):
        _stream(tmp_path / "ds", max_corrupt_fraction=1.5)


def test_an_error_raised_in_a_loader_worker_is_reported_by_its_own_message(tmp_path: Path) -> None:
    from dit_policy.errors import CorruptDataError, one_line

    episodes = _episodes(4)
    _write(tmp_path / "ds", episodes, per_shard=2)
    for i in range(3):
        _rewrite_member(tmp_path / "ds" / f"shard-00000{i // 2}.tar", f"ep{i:03d}.state.npy", b"garbage")
    loader = make_loader(_stream(tmp_path / "ds"), num_workers=1, seed=0)
    with pytest.raises(CorruptDataError) as info:  # torch re-raises the worker's error type
        list(loader)  # the ceiling is checked at the end of the pass at the latest
    assert "Original Traceback" in str(info.value)
    line = one_line(info.value)
    assert line.startswith("3 of 4 records read from") and "Traceback" not in line and "\n" not in line
