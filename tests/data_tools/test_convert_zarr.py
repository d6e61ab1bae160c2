"""`convert zarr`: Diffusion Policy ReplayBuffer stores, built here with zarr in the published layout
(`data/<key>` concatenated over episodes, `meta/episode_ends`), round-trip losslessly (png) into shards."""

from __future__ import annotations

import numpy as np
import pytest

from data_tools.convert import ConvertError, ConvertOptions, convert
from data_tools.shards import read_dataset as read_back

zarr = pytest.importorskip("zarr")
ZARR3 = int(zarr.__version__.split(".")[0]) >= 3
ENDS = [3, 7, 12]


def _group(store):
    """A root group in zarr format 2, what Diffusion Policy (zarr 2) writes, with either zarr version."""
    return zarr.open_group(store, mode="w", zarr_format=2) if ZARR3 else zarr.open_group(store, mode="w")


def _put(group, name: str, array: np.ndarray) -> None:
    if ZARR3:
        chunks = (2, *array.shape[1:])
        group.create_array(name, shape=array.shape, dtype=array.dtype, chunks=chunks)[...] = array
    else:
        group.create_dataset(name, data=array, chunks=(2, *array.shape[1:]))


def write_replay(store, ends=ENDS, channel_first: bool = False, float_img: bool = False, **override) -> dict:
    """A PushT-like ReplayBuffer at `store` (a path or a zarr store); returns {key: array} of data/."""
    n = ends[-1]
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (n, 16, 12, 3), dtype=np.uint8)  # (N, H, W, 3)
    arrays = {
        "action": rng.uniform(0, 512, (n, 2)).astype(np.float32),
        "state": rng.uniform(0, 512, (n, 5)).astype(np.float32),
        "keypoint": rng.normal(size=(n, 9, 2)).astype(np.float32),
        "n_contacts": rng.integers(0, 3, (n, 1)).astype(np.float32),
        "img": img,
    }
    stored = dict(arrays, **override)
    if channel_first:
        stored["img"] = stored["img"].transpose(0, 3, 1, 2)  # (N, 3, H, W)
    if float_img:
        stored["img"] = stored["img"].astype(np.float32)
    root = _group(store)
    data, meta = root.create_group("data"), root.create_group("meta")
    for key, value in stored.items():
        _put(data, key, value)
    _put(meta, "episode_ends", np.asarray(ends, dtype=np.int64))
    return arrays


def _check(episodes: dict, arrays: dict, task: str, state_keys=("state",), cameras=("img",)) -> None:
    starts = [0, *ENDS[:-1]]
    assert list(episodes) == [f"{task}__{e:06d}" for e in range(len(ENDS))]
    for e, (s, t) in enumerate(zip(starts, ENDS)):
        ep = episodes[f"{task}__{e:06d}"]
        state = np.concatenate([arrays[k][s:t].reshape(t - s, -1) for k in state_keys], axis=1)
        np.testing.assert_array_equal(ep["state"], state)
        np.testing.assert_array_equal(ep["action"], arrays["action"][s:t])
        for cam in cameras:
            np.testing.assert_array_equal(ep["frames"][cam], arrays[cam][s:t])
        assert ep["meta"]["frames"] == [s, t] and ep["meta"]["length"] == t - s


def test_pusht_round_trip(tmp_path):
    src = tmp_path / "pusht_cchi_v7_replay.zarr"
    arrays = write_replay(str(src))
    manifest = convert("zarr", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False,
                       episodes_per_shard=2)
    _, episodes = read_back(tmp_path / "out")
    task = "pusht_cchi_v7_replay"
    _check(episodes, arrays, task)
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["action_dim"], emb["fps"]) == ("pusht", 5, 2, 10.0)
    assert emb["state_names"][0] == "agent_x" and emb["action_names"] == ["target_x", "target_y"]
    assert [(c["name"], c["height"], c["width"]) for c in emb["cameras"]] == [("img", 16, 12)]
    assert manifest["tasks"] == [task]
    assert manifest["instructions"] == {task: {"train": ["pusht cchi v7 replay"]}}
    assert len(manifest["shards"]) == 2 and manifest["num_frames"] == ENDS[-1]
    seg = episodes[f"{task}__000001"]["meta"]["segments"]
    assert seg == [{"start": 0, "end": 4, "instruction": "pusht cchi v7 replay"}]
    assert manifest["provenance"]["source_episodes"] == 3


def test_keys_float_channel_first_images_and_instruction(tmp_path):
    """Flattened keypoints joined to the state; float32 channel-first pixels become uint8 (T, H, W, 3)."""
    src = tmp_path / "my_task.zarr"
    arrays = write_replay(str(src), channel_first=True, float_img=True)
    opts = ConvertOptions(codec="png", instruction="push the T into the target", fps=5,
                          embodiment="sim_pusher", keys={"state": "state,keypoint"})
    manifest = convert("zarr", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")
    _check(episodes, arrays, "my_task", state_keys=("state", "keypoint"))
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["fps"]) == ("sim_pusher", 23, 5.0)
    assert emb["state_names"][5:7] == ["keypoint_0", "keypoint_1"]
    assert {ep["meta"]["instruction"] for ep in episodes.values()} == {"push the T into the target"}


def test_zip_store_and_no_cameras(tmp_path):
    from zarr.storage import ZipStore

    src = tmp_path / "replay.zarr.zip"
    store = ZipStore(str(src), mode="w")
    arrays = write_replay(store)
    store.close()
    opts = ConvertOptions(codec="png", limit=2, keys={"cameras": ""})
    manifest = convert("zarr", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")
    assert manifest["embodiment"]["cameras"] == [] and manifest["embodiment"]["name"] == "zarr"
    assert list(episodes) == ["replay__000000", "replay__000001"]
    np.testing.assert_array_equal(episodes["replay__000001"]["state"], arrays["state"][3:7])


def test_zarr_format_3_store(tmp_path):
    if not ZARR3:
        pytest.skip("zarr format 3 needs zarr >= 3")
    src = tmp_path / "v3.zarr"
    root = zarr.open_group(str(src), mode="w", zarr_format=3)
    root.create_group("data").create_array("action", shape=(4, 2), dtype="f4")[...] = np.ones((4, 2))
    root["data"].create_array("state", shape=(4, 3), dtype="f8")[...] = np.arange(12).reshape(4, 3)
    root.create_group("meta").create_array("episode_ends", shape=(2,), dtype="i8")[...] = [1, 4]
    convert("zarr", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    _, episodes = read_back(tmp_path / "out")
    np.testing.assert_array_equal(episodes["v3__000001"]["state"], np.arange(3, 12).reshape(3, 3))


@pytest.mark.parametrize("ends, message", [
    ([3, 3, 12], r"\[meta/episode_ends\]: must be strictly increasing and positive, entry 1 is 3"),
    ([0, 7, 12], r"\[meta/episode_ends\]: must be strictly increasing and positive, entry 0 is 0"),
    ([3, 7, 11], r"\[meta/episode_ends\]: last end is 11, but the data arrays hold 12 frames"),
])
def test_bad_episode_ends(tmp_path, ends, message):
    src = tmp_path / "bad.zarr"
    write_replay(str(src))
    meta = zarr.open_group(str(src), mode="a")["meta"]
    meta["episode_ends"][...] = np.asarray(ends)
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=message):
        convert("zarr", src, out, ConvertOptions(codec="png"), progress=False)
    assert not out.exists()


def test_arrays_of_different_lengths_and_missing_keys(tmp_path):
    src = tmp_path / "ragged.zarr"
    write_replay(str(src), state=np.zeros((11, 5), np.float32))
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"ragged\.zarr \[data/state\]: has 11 frames, data/action 12"):
        convert("zarr", src, out, ConvertOptions(codec="png"), progress=False)
    with pytest.raises(ConvertError, match=r"\[data/wrist\]: missing"):
        convert("zarr", src, out, ConvertOptions(codec="png", keys={"state": "keypoint", "cameras": "wrist"}),
                progress=False)
    with pytest.raises(ConvertError, match=r"\[data/img\]: has 11 frames"):
        write_replay(str(tmp_path / "img.zarr"), img=np.zeros((11, 4, 4, 3), np.uint8))
        convert("zarr", tmp_path / "img.zarr", out, ConvertOptions(codec="png"), progress=False)
    not_zarr = tmp_path / "empty_dir"
    not_zarr.mkdir()
    with pytest.raises(ConvertError, match=r"empty_dir"):
        convert("zarr", not_zarr, out, ConvertOptions(codec="png"), progress=False)
    assert not out.exists()


def test_nan_mid_stream_leaves_nothing(tmp_path):
    src = tmp_path / "nan.zarr"
    write_replay(str(src))
    zarr.open_group(str(src), mode="a")["data/action"][10, 1] = np.nan  # the last episode
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"\[data/action\]: contains NaN"):
        convert("zarr", src, out, ConvertOptions(codec="png"), progress=False, episodes_per_shard=1)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["nan.zarr"]
