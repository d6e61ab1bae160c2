"""`convert calvin`: a CALVIN split directory, built here with numpy in the published layout (one
`episode_XXXXXXX.npz` per frame, `ep_start_end_ids.npy`, `lang_annotations/auto_lang_ann.npy`), round-trips
losslessly (png) into shards, in both the language-window and the play mode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from data_tools.convert import ConvertError, ConvertOptions, convert
from data_tools.shards import iter_tar_samples, shard_paths
from data_tools.shards import read_dataset as read_back

RECORDINGS = [[0, 14], [15, 29]]  # inclusive frame ids
# inclusive frame windows; (5, 12) overlaps (2, 7) and (18, 20) lies inside (16, 25)
WINDOWS = [(2, 7), (5, 12), (16, 25), (18, 20)]
TEXTS = ["open the drawer", "push the sliding door left", "turn on the lightbulb", "lift the red block"]
TASKS = ["open_drawer", "move_slider_left", "turn_on_lightbulb", "lift_red_block_table"]


def write_calvin(root: Path, windows=WINDOWS) -> dict[str, np.ndarray]:
    """A tiny CALVIN split; returns {key: (N, ...)} of every frame's arrays in frame order."""
    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    n = RECORDINGS[-1][1] + 1
    arrays = {
        "actions": rng.normal(size=(n, 7)).astype(np.float32),
        "rel_actions": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        "robot_obs": rng.normal(size=(n, 15)).astype(np.float32),
        "scene_obs": rng.normal(size=(n, 24)).astype(np.float32),
        "rgb_static": rng.integers(0, 256, (n, 20, 20, 3), dtype=np.uint8),
        "rgb_gripper": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
        "depth_static": rng.uniform(0, 2, (n, 20, 20)).astype(np.float32),
    }
    for i in range(n):
        np.savez_compressed(root / f"episode_{i:07d}.npz", **{k: v[i] for k, v in arrays.items()})
    np.save(root / "ep_start_end_ids.npy", np.array(RECORDINGS))
    (root / "lang_annotations").mkdir()
    ann = {
        "language": {"ann": TEXTS[: len(windows)], "task": TASKS[: len(windows)],
                     "emb": rng.normal(size=(len(windows), 1, 384)).astype(np.float32)},
        "info": {"episodes": [], "indx": list(windows)},
    }
    np.save(root / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)
    return arrays


@pytest.fixture(scope="module")
def calvin(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("calvin") / "task_D_D" / "training"
    return root, write_calvin(root)


def test_language_windows(calvin, tmp_path):
    src, arrays = calvin
    manifest = convert("calvin", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    _, episodes = read_back(tmp_path / "out")
    assert list(episodes) == [f"lang__{i:06d}" for i in range(len(WINDOWS))]
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["action_dim"], emb["fps"]) == ("calvin_franka", 15, 7, 30.0)
    assert emb["state_names"][6] == "gripper_width" and emb["action_names"][0] == "delta_x"
    assert emb["action_space"] == "delta_eef_xyz_euler+gripper"
    assert [(c["name"], c["height"]) for c in emb["cameras"]] == [("rgb_static", 20), ("rgb_gripper", 8)]
    assert manifest["dataset"] == "calvin_task_D_D_training"
    assert manifest["tasks"] == TASKS
    assert manifest["instructions"] == {t: {"train": [x]} for t, x in zip(TASKS, TEXTS)}
    for i, (s, e) in enumerate(WINDOWS):
        ep = episodes[f"lang__{i:06d}"]
        np.testing.assert_array_equal(ep["state"], arrays["robot_obs"][s : e + 1])
        np.testing.assert_array_equal(ep["action"], arrays["rel_actions"][s : e + 1])
        for cam in ("rgb_static", "rgb_gripper"):
            np.testing.assert_array_equal(ep["frames"][cam], arrays[cam][s : e + 1])
        meta = ep["meta"]
        segment = {"start": 0, "end": e - s + 1, "instruction": TEXTS[i], "subtask": TASKS[i]}
        assert meta["segments"] == [segment]
        assert (meta["task"], meta["instruction"], meta["source_frames"]) == (TASKS[i], TEXTS[i], [s, e])


def _tiles(segments: list[dict], length: int) -> bool:
    return (segments[0]["start"] == 0 and segments[-1]["end"] == length
            and all(a["end"] == b["start"] for a, b in zip(segments, segments[1:]))
            and all(s["end"] > s["start"] for s in segments))


def test_play_mode_tiles_recordings(calvin, tmp_path):
    src, arrays = calvin
    keys = {"mode": "play", "state": "robot_obs,scene_obs", "action": "actions", "cameras": "rgb_static"}
    opts = ConvertOptions(codec="png", keys=keys)
    manifest = convert("calvin", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")
    assert list(episodes) == ["play__0000000_0000014", "play__0000015_0000029"]
    assert manifest["embodiment"]["state_dim"] == 39 and manifest["embodiment"]["action_names"][0] == "tcp_x"
    first = episodes["play__0000000_0000014"]["meta"]["segments"]
    assert first == [
        {"start": 0, "end": 2, "instruction": ""},
        {"start": 2, "end": 8, "instruction": TEXTS[0], "subtask": TASKS[0]},
        {"start": 8, "end": 13, "instruction": TEXTS[1], "subtask": TASKS[1]},  # starts after the earlier one
        {"start": 13, "end": 15, "instruction": ""},
    ]
    second = episodes["play__0000015_0000029"]["meta"]["segments"]
    assert second == [
        {"start": 0, "end": 1, "instruction": ""},
        {"start": 1, "end": 11, "instruction": TEXTS[2], "subtask": TASKS[2]},  # (18, 20) inside: dropped
        {"start": 11, "end": 15, "instruction": ""},
    ]
    assert manifest["provenance"]["overlapping_annotations"] == {"trimmed": 1, "dropped": 1}
    assert manifest["tasks"] == TASKS[:3]
    for key, (s, e) in zip(episodes, RECORDINGS):
        ep = episodes[key]
        assert ep["meta"]["task"] == "play" and ep["meta"]["source_frames"] == [s, e]
        np.testing.assert_array_equal(ep["state"], np.concatenate([arrays["robot_obs"], arrays["scene_obs"]],
                                                                  1)[s : e + 1])
        np.testing.assert_array_equal(ep["action"], arrays["actions"][s : e + 1])
        np.testing.assert_array_equal(ep["frames"]["rgb_static"], arrays["rgb_static"][s : e + 1])


def test_play_mode_chunks_and_stream_windows(calvin, tmp_path):
    """Pieces of at most `chunk` frames, each tiled; the repo's stream decodes them and cuts windows from
    every segment, the empty-instruction ones included."""
    from dit_policy.data.stream import decode_episode
    from dit_policy.data.windows import cut_windows

    src, arrays = calvin
    opts = ConvertOptions(codec="png", keys={"mode": "play", "chunk": "6", "cameras": ""})
    manifest = convert("calvin", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")
    assert [ep["meta"]["length"] for ep in episodes.values()] == [6, 6, 3, 6, 6, 3]
    assert list(episodes)[1] == "play__0000006_0000011"
    state = np.concatenate([ep["state"] for ep in episodes.values()])
    np.testing.assert_array_equal(state, arrays["robot_obs"])
    windows = []
    for path in shard_paths(tmp_path / "out", manifest):
        for key, files in iter_tar_samples(path):
            ep = episodes[key]
            assert _tiles(ep["meta"]["segments"], ep["meta"]["length"])
            decoded = decode_episode({"__key__": key, **files}, 15, 7)
            windows += list(cut_windows(decoded, obs_horizon=2, action_horizon=4))
    assert len(windows) == len(arrays["robot_obs"])  # tiling segments: one window per frame
    assert {w["instruction"] for w in windows} == {"", *TEXTS[:3]}
    piece = episodes["play__0000006_0000011"]["meta"]["segments"]  # recording frames 6..11
    assert piece == [{"start": 0, "end": 2, "instruction": TEXTS[0], "subtask": TASKS[0]},
                     {"start": 2, "end": 6, "instruction": TEXTS[1], "subtask": TASKS[1]}]


def test_instruction_override_and_limit(calvin, tmp_path):
    src, _ = calvin
    opts = ConvertOptions(codec="png", instruction="do something", limit=1,
                          keys={"mode": "play", "cameras": ""})
    manifest = convert("calvin", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")
    assert list(episodes) == ["play__0000000_0000014"]
    assert episodes["play__0000000_0000014"]["meta"]["segments"] == [
        {"start": 0, "end": 15, "instruction": "do something"}]
    assert manifest["tasks"] == ["play"] and manifest["instructions"] == {"play": {"train": ["do something"]}}


def test_missing_frame_file(tmp_path):
    src = tmp_path / "training"
    write_calvin(src)
    (src / "episode_0000006.npz").unlink()
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"episode_0000006\.npz: missing"):
        convert("calvin", src, out, ConvertOptions(codec="png"), progress=False)
    assert not out.exists()


def test_inconsistent_shape_names_file_and_key(tmp_path):
    """A bad frame in the last window surfaces while writing: the error names it, nothing is left behind."""
    src = tmp_path / "training"
    arrays = write_calvin(src)
    frame = {k: v[20] for k, v in arrays.items()}
    frame["robot_obs"] = frame["robot_obs"][:14]
    np.savez(src / "episode_0000020.npz", **frame)
    out = tmp_path / "out"
    message = r"episode_0000020\.npz \[robot_obs\]: shape \(14,\), expected \(15,\)"
    with pytest.raises(ConvertError, match=message):
        convert("calvin", src, out, ConvertOptions(codec="png"), progress=False, episodes_per_shard=1)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["training"]


def test_layout_errors(tmp_path):
    src = tmp_path / "training"
    arrays = write_calvin(src, windows=[(2, 7), (12, 17)])  # (12, 17) crosses the recordings' boundary
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"auto_lang_ann\.npy \[info\.indx\]: window 1 \[12, 17\] lies in"):
        convert("calvin", src, out, ConvertOptions(codec="png"), progress=False)
    (src / "lang_annotations" / "auto_lang_ann.npy").unlink()
    with pytest.raises(ConvertError, match=r"auto_lang_ann\.npy: missing"):
        convert("calvin", src, out, ConvertOptions(codec="png"), progress=False)
    with pytest.raises(ConvertError, match=r"episode_0000000\.npz \[rgb_tactile\]: missing"):
        opts = ConvertOptions(codec="png", keys={"mode": "play", "cameras": "rgb_tactile"})
        convert("calvin", src, out, opts, progress=False)
    frame = {k: v[0] for k, v in arrays.items()}
    np.savez(src / "episode_0000000.npz", **frame, extra=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ConvertError, match=r"episode_0000000\.npz: cannot be read"):  # pickles stay off
        convert("calvin", src, out, ConvertOptions(codec="png", keys={"mode": "play", "state": "extra"}),
                progress=False)
    assert not out.exists()
