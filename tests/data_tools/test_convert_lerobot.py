"""Tests of `dit-data convert lerobot`: small LeRobot v3.0 datasets built here with pyarrow and PyAV,
converted, and read back through the shards; plus the errors a malformed source must give, and atomicity."""

from __future__ import annotations

import io
import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from data_tools.cli import main
from data_tools.convert import FORMATS, convert
from data_tools.convert.common import ConvertError, ConvertOptions
from data_tools.convert.lerobot import _VideoReader
from data_tools.inspect_tools import validate_dataset
from data_tools.shards import iter_tar_samples, load_manifest, shard_paths
from dit_policy.data import codecs

FPS = 20
S, A, H, W = 6, 3, 32, 32
TASKS = ["pick up the red block", "open the drawer"]
CAM = "observation.images.front"
DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def _encode_mp4(path: Path, frames: np.ndarray) -> None:
    """frames (T, H, W, 3) uint8 -> one H.264 mp4 at FPS, frame i at i / FPS seconds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def _decode_mp4(path: Path) -> np.ndarray:
    """What PyAV decodes from a source mp4: (T, H, W, 3) uint8, the ground truth for video frames."""
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(container.streams.video[0])])


def _png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def make_lerobot(root: Path, lengths=(12, 9, 7), camera: str | None = "video", per_file: int = 2,
                 task_switch: bool = False, short_video: int = 0) -> dict:
    """Write a LeRobot v3.0 dataset; return the truth per episode: state, action, task(s), frames.

    `per_file` episodes share a data file and a video file; `task_switch` makes episode 0 change task
    half-way; `short_video` drops that many frames from the end of the first video file.
    """
    rng = np.random.default_rng(0)
    truth: dict = {"state": [], "action": [], "tasks": [], "frames": []}
    groups = [list(range(len(lengths)))[i:i + per_file] for i in range(0, len(lengths), per_file)]
    episode_rows, index = [], 0
    for file_index, group in enumerate(groups):
        rows: dict[str, list] = {k: [] for k in ("episode_index", "frame_index", "index", "timestamp",
                                                 "task_index", "observation.state", "action", "language")}
        rows[CAM] = []
        video_frames, offset = [], 0.0
        for ep in group:
            n = lengths[ep]
            state = rng.normal(size=(n, S)).astype(np.float32)  # (T, S)
            action = rng.uniform(-1, 1, size=(n, A)).astype(np.float32)  # (T, A)
            task_index = np.full(n, ep % 2)
            if task_switch and ep == 0:
                task_index[n // 2:] = 1
            frames = rng.integers(0, 256, size=(n, H, W, 3), dtype=np.uint8)  # (T, H, W, 3)
            truth["state"].append(state)
            truth["action"].append(action)
            truth["tasks"].append([TASKS[i] for i in task_index])
            truth["frames"].append(frames)
            rows["episode_index"] += [ep] * n
            rows["frame_index"] += list(range(n))
            rows["index"] += list(range(index, index + n))
            rows["timestamp"] += [i / FPS for i in range(n)]
            rows["task_index"] += task_index.tolist()
            rows["observation.state"] += state.tolist()
            rows["action"] += action.tolist()
            rows["language"] += [f"instruction {ep}"] * n
            rows[CAM] += [{"bytes": _png(f), "path": f"frame_{ep}_{i}.png"} for i, f in enumerate(frames)]
            video_frames.append(frames)
            episode_rows.append({
                "episode_index": ep, "length": n, "tasks": sorted({TASKS[i] for i in task_index}),
                "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": index, "dataset_to_index": index + n,
                f"videos/{CAM}/chunk_index": 0, f"videos/{CAM}/file_index": file_index,
                f"videos/{CAM}/from_timestamp": offset, f"videos/{CAM}/to_timestamp": offset + n / FPS,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "stats/observation.state/mean": state.mean(0).tolist(),
            })
            index += n
            offset += n / FPS
        table = {
            "episode_index": pa.array(rows["episode_index"], pa.int64()),
            "frame_index": pa.array(rows["frame_index"], pa.int64()),
            "index": pa.array(rows["index"], pa.int64()),
            "timestamp": pa.array(rows["timestamp"], pa.float32()),
            "task_index": pa.array(rows["task_index"], pa.int64()),
            "observation.state": pa.array(rows["observation.state"], pa.list_(pa.float32(), S)),  # fixed size
            "action": pa.array(rows["action"], pa.list_(pa.float32())),  # variable-size list
            "language": pa.array(rows["language"], pa.string()),
        }
        if camera == "image":
            table[CAM] = pa.array(rows[CAM], pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        path = root / DATA.format(chunk_index=0, file_index=file_index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table), path)
        if camera == "video":
            mp4 = root / VIDEO.format(video_key=CAM, chunk_index=0, file_index=file_index)
            frames = np.concatenate(video_frames)  # (sum T, H, W, 3)
            _encode_mp4(mp4, frames[: len(frames) - (short_video if file_index == 0 else 0)])
            decoded, start = _decode_mp4(mp4), 0
            for ep in group:  # the truth is what the source decodes to, not what was encoded (H.264 is lossy)
                truth["frames"][ep] = decoded[start:start + lengths[ep]]
                start += lengths[ep]
    if camera != "video":
        episode_rows = [{k: v for k, v in r.items() if not k.startswith("videos/")} for r in episode_rows]
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0, 1], pa.int64()), "task": TASKS}),
                   root / "meta/tasks.parquet")
    features = {
        "observation.state": {"dtype": "float32", "shape": [S], "names": [f"joint_{i}" for i in range(S)]},
        "action": {"dtype": "float32", "shape": [A], "names": {"motors": ["x", "y", "gripper"]}},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "language": {"dtype": "string", "shape": [1], "names": None},
    }
    if camera is not None:
        features[CAM] = {"dtype": camera, "shape": [H, W, 3], "names": ["height", "width", "channels"],
                         "info": {"video.fps": FPS, "video.codec": "h264"} if camera == "video" else None}
    info = {
        "codebase_version": "v3.0", "robot_type": "so100", "fps": FPS, "total_episodes": len(lengths),
        "total_frames": sum(lengths), "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200, "splits": {"train": f"0:{len(lengths)}"}, "data_path": DATA,
        "video_path": VIDEO if camera == "video" else None, "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return truth


def read_back(out: Path) -> dict[str, dict]:
    """Every episode of a converted dataset through the repo's own readers: meta, state, action, frames."""
    manifest = load_manifest(out)
    episodes = {}
    for shard in shard_paths(out, manifest):
        for key, files in iter_tar_samples(shard):
            ep = {"meta": json.loads(files["meta.json"]), "state": np.load(io.BytesIO(files["state.npy"])),
                  "action": np.load(io.BytesIO(files["action.npy"]))}
            for cam in manifest["embodiment"]["cameras"]:
                ep[cam["name"]] = codecs.decode_frames(files[cam["file"]], cam["codec"])
            episodes[key] = ep
    return episodes


@pytest.fixture(scope="module")
def video_src(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("lerobot") / "video_ds"
    return root, make_lerobot(root, camera="video", task_switch=True)


@pytest.fixture(scope="module")
def image_src(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("lerobot") / "image_ds"
    return root, make_lerobot(root, camera="image")


def test_video_dataset_round_trip(video_src, tmp_path: Path) -> None:
    src, truth = video_src
    out = tmp_path / "out"
    manifest = convert("lerobot", src, out, ConvertOptions(codec="png"), progress=False, episodes_per_shard=2)
    emb = manifest["embodiment"]
    assert emb["name"] == "so100" and emb["state_dim"] == S and emb["action_dim"] == A and emb["fps"] == FPS
    assert emb["state_names"] == [f"joint_{i}" for i in range(S)]
    assert emb["action_names"] == ["x", "y", "gripper"]
    assert emb["cameras"] == [{"name": "front", "height": H, "width": W, "codec": "png",
                               "file": "front.pngs"}]
    assert manifest["num_episodes"] == 3 and manifest["num_frames"] == 28 and len(manifest["shards"]) == 2
    assert manifest["tasks"] == TASKS
    assert manifest["instructions"] == {t: {"train": [t]} for t in TASKS}
    prov = manifest["provenance"]
    assert prov["format"] == "lerobot" and prov["converter"] == "data_tools.convert.lerobot"
    assert prov["source"] == str(src.resolve()) and prov["codebase_version"] == "v3.0"
    assert prov["key_map"] == {"state": "observation.state", "action": "action", "cameras": CAM,
                               "instruction": "task"}
    assert {"dit_policy_version", "created", "episodes_per_second"} <= set(prov)
    episodes = read_back(out)
    assert sorted(episodes) == [f"episode_{i:06d}" for i in range(3)]
    for i, ep in enumerate(episodes[f"episode_{i:06d}"] for i in range(3)):
        np.testing.assert_array_equal(ep["state"], truth["state"][i])
        np.testing.assert_array_equal(ep["action"], truth["action"][i])
        np.testing.assert_array_equal(ep["front"], truth["frames"][i])  # exactly what PyAV decodes
        assert ep["meta"]["task"] == ep["meta"]["instruction"] == truth["tasks"][i][0]
        assert ep["meta"]["length"] == len(truth["state"][i]) and ep["meta"]["embodiment"] == "so100"
    half = len(truth["state"][0]) // 2
    assert episodes["episode_000000"]["meta"]["segments"] == [  # episode 0 changes task half-way
        {"start": 0, "end": half, "instruction": TASKS[0], "subtask": TASKS[0]},
        {"start": half, "end": 12, "instruction": TASKS[1], "subtask": TASKS[1]},
    ]
    assert episodes["episode_000001"]["meta"]["segments"] == [{"start": 0, "end": 9, "instruction": TASKS[1]}]
    assert validate_dataset(out).ok


def test_video_reader_seeks_back(video_src) -> None:
    """Episodes read out of order (a rewind within a file, then a jump to another) still get their frames."""
    src, truth = video_src
    reader = _VideoReader(src, CAM)
    file0, file1 = (VIDEO.format(video_key=CAM, chunk_index=0, file_index=i) for i in (0, 1))
    try:
        for rel, start, n, ep in [(file0, 12 / FPS, 9, 1), (file0, 0.0, 12, 0), (file1, 0.0, 7, 2),
                                  (file0, 12 / FPS, 9, 1)]:
            frames = reader.read(rel, start, start + n / FPS, n, 0.5 / FPS, ep)
            np.testing.assert_array_equal(frames, truth["frames"][ep])
        with pytest.raises(ConvertError, match=r"file-000\.mp4 .*episode 0: 21 video frames .* has 25"):
            reader.read(file0, 0.0, 25 / FPS, 25, 0.5 / FPS, 0)
    finally:
        reader.close()


def test_image_dataset_with_options(image_src, tmp_path: Path) -> None:
    src, truth = image_src
    opts = ConvertOptions(codec="png", embodiment="my_arm", instruction="tidy up", limit=2)
    manifest = convert("lerobot", src, tmp_path / "out", opts, progress=False)
    assert manifest["embodiment"]["name"] == "my_arm" and manifest["num_episodes"] == 2
    assert manifest["instructions"] == {TASKS[0]: {"train": ["tidy up"]}, TASKS[1]: {"train": ["tidy up"]}}
    episodes = read_back(tmp_path / "out")
    for i in range(2):
        ep = episodes[f"episode_{i:06d}"]
        np.testing.assert_array_equal(ep["front"], truth["frames"][i])  # PNG in parquet -> png: lossless
        np.testing.assert_array_equal(ep["state"], truth["state"][i])
        assert ep["meta"]["instruction"] == "tidy up" and ep["meta"]["task"] == TASKS[i % 2]


def test_instruction_column_and_state_only(image_src, tmp_path: Path) -> None:
    src, _ = image_src
    opts = ConvertOptions(keys={"instruction": "language", "cameras": ""}, codec="jpeg")
    manifest = convert("lerobot", src, tmp_path / "out", opts, progress=False)
    assert manifest["embodiment"]["cameras"] == []
    episodes = read_back(tmp_path / "out")
    assert [episodes[f"episode_{i:06d}"]["meta"]["instruction"] for i in range(3)] == [
        f"instruction {i}" for i in range(3)]


def _rewrite(path: Path, fn) -> None:
    pq.write_table(fn(pq.read_table(path)), path)


def test_wrong_version_names_it(tmp_path: Path) -> None:
    make_lerobot(tmp_path / "src", camera=None)
    info = json.loads((tmp_path / "src/meta/info.json").read_text())
    (tmp_path / "src/meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(ConvertError, match=r"meta/info\.json \[codebase_version\]: found 'v2\.1'.*v3\.0"):
        convert("lerobot", tmp_path / "src", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_missing_column_and_feature_name_file_and_key(tmp_path: Path) -> None:
    make_lerobot(tmp_path / "src", camera=None)
    data = tmp_path / "src/data/chunk-000/file-001.parquet"
    _rewrite(data, lambda t: t.drop_columns(["action"]))
    with pytest.raises(ConvertError, match=r"data/chunk-000/file-001\.parquet \[action\]: column missing"):
        convert("lerobot", tmp_path / "src", tmp_path / "out", progress=False)
    opts = ConvertOptions(keys={"state": "observation.joints"})
    with pytest.raises(ConvertError, match=r"meta/info\.json \[observation\.joints\]: no such feature"):
        convert("lerobot", tmp_path / "src", tmp_path / "out", opts, progress=False)
    with pytest.raises(ValueError, match="unknown key role"):
        convert("lerobot", tmp_path / "src", tmp_path / "out", ConvertOptions(keys={"joints": "x"}))


def test_ragged_episodes(tmp_path: Path) -> None:
    make_lerobot(tmp_path / "src", camera=None)
    data = tmp_path / "src/data/chunk-000/file-000.parquet"
    original = pq.read_table(data)

    def null_action(t: pa.Table) -> pa.Table:  # the last frame of episode 0 has a state but no action
        action = t.column("action").to_pylist()
        action[11] = None
        column = pa.array(action, pa.list_(pa.float32()))
        return t.set_column(t.column_names.index("action"), "action", column)

    _rewrite(data, null_action)
    with pytest.raises(ConvertError, match=r"file-000\.parquet \[action\]: 1 of 21 rows are null, first "
                                           r"episode 0 frame 11 \(a ragged"):
        convert("lerobot", tmp_path / "src", tmp_path / "out", progress=False)
    pq.write_table(original.slice(0, 20), data)  # episode 1 loses its last frame
    with pytest.raises(ConvertError, match=r"\[episode_index\]: episode 1 has 8 rows, .* length 9"):
        convert("lerobot", tmp_path / "src", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_short_and_corrupt_videos_name_the_file(tmp_path: Path) -> None:
    make_lerobot(tmp_path / "short", camera="video", short_video=3)
    with pytest.raises(ConvertError, match=r"file-000\.mp4 \[observation\.images\.front\]: holds 18 frames"):
        convert("lerobot", tmp_path / "short", tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    make_lerobot(tmp_path / "bad", lengths=(5, 4, 6), camera="video")
    mp4 = tmp_path / "bad" / VIDEO.format(video_key=CAM, chunk_index=0, file_index=1)
    mp4.write_bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(ConvertError, match=r"file-001\.mp4 \[observation\.images\.front\]: cannot be opened"):
        convert("lerobot", tmp_path / "bad", tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    assert not (tmp_path / "out").exists()


def test_failure_midway_leaves_nothing_and_keeps_existing(image_src, tmp_path: Path) -> None:
    src, _ = image_src
    bad = tmp_path / "bad"
    make_lerobot(bad, camera="image")
    data = bad / "data/chunk-000/file-001.parquet"  # episode 2's first image: not a PNG any more

    def corrupt(t: pa.Table) -> pa.Table:
        images = t.column(CAM).to_pylist()
        images[0] = {"bytes": b"\x89PNG broken", "path": None}
        return t.set_column(t.column_names.index(CAM), CAM, pa.array(images, t.schema.field(CAM).type))

    _rewrite(data, corrupt)
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"file-001\.parquet \[observation\.images\.front\]: episode 2 "
                                           r"frame 0"):
        convert("lerobot", bad, out, ConvertOptions(codec="png"), progress=False, episodes_per_shard=1)
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]  # no temporary directory left either
    convert("lerobot", src, out, ConvertOptions(codec="png"), progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ConvertError, match="episode 2 frame 0"):
        convert("lerobot", bad, out, ConvertOptions(codec="png"), overwrite=True, progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    with pytest.raises(ValueError, match="would replace the source"):
        convert("lerobot", src, src, overwrite=True, progress=False)


def test_cli(video_src, tmp_path: Path, capsys) -> None:
    assert "lerobot" in FORMATS
    src, truth = video_src
    out = tmp_path / "out"
    code = main(["convert", "lerobot", str(src), "--out", str(out), "--codec", "jpeg", "--no-progress",
                 "--instruction-key", "task", "--key", "state=observation.state", "--episodes-per-shard", "1",
                 "--limit", "2", "--embodiment", "arm"])
    assert code == 0
    assert "converted 2 lerobot episodes (21 frames)" in capsys.readouterr().out
    manifest = load_manifest(out)
    assert manifest["embodiment"]["name"] == "arm" and len(manifest["shards"]) == 2
    with pytest.raises(SystemExit, match=r"^dit-data: error: .*not empty"):
        main(["convert", "lerobot", str(src), "--out", str(out), "--no-progress"])
    with pytest.raises(SystemExit) as err:
        main(["convert", "lerobot", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o2")])
    assert str(err.value).startswith("dit-data: error: ") and "\n" not in str(err.value)
    with pytest.raises(SystemExit, match="unknown key role"):
        main(["convert", "lerobot", str(src), "--out", str(tmp_path / "o3"), "--key", "joints=x"])
    with pytest.raises(SystemExit, match="contradicts"):
        main(["convert", "lerobot", str(src), "--out", str(tmp_path / "o4"), "--key", "instruction=a",
              "--instruction-key", "b"])
