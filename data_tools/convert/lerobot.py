"""LeRobot v3.0 datasets -> episode shards.

The layout read (codebase_version "v3.0"; older versions are refused, naming the version found):

    meta/info.json                              codebase_version, fps, robot_type, features {key: {dtype,
                                                shape, names}}, data_path / video_path templates
    meta/tasks.parquet                          task_index -> task string (the pandas index, column `task`)
    meta/episodes/chunk-XXX/file-XXX.parquet    one row per episode: episode_index, length, tasks,
                                                data/chunk_index, data/file_index, and per video key
                                                videos/<key>/{chunk_index, file_index, from_timestamp,
                                                to_timestamp}
    data/chunk-XXX/file-XXX.parquet             one row per frame, many episodes per file: episode_index,
                                                frame_index, timestamp, task_index, observation.state, action,
                                                and image features as {bytes, path} structs (PNG/JPEG)
    videos/<key>/chunk-XXX/file-XXX.mp4         many episodes back to back; an episode's frames are those
                                                with timestamps in [from_timestamp, to_timestamp)

Key map (`--key ROLE=KEY`): `state` and `action` name features (comma-separated keys are concatenated),
`cameras` the visual features (`*` = every feature of dtype video or image; the camera name is the key
without `observation.images.`), `instruction` is `task` (the frame's task string) or a string column of
meta/episodes (one instruction per episode) or of the data files (one per frame). An episode becomes one
segment per run of equal (task, instruction), usually a single one.

`open_source` reads the metadata, the state/action/task columns of every episode it will convert and the
header of every video file, so wrong versions, missing keys, ragged episodes, short or unreadable videos
fail before any shard is written. Video files are then decoded sequentially, one episode after another,
seeking only when an episode does not start where the previous one ended.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from data_tools.convert.common import (
    ConvertError,
    ConvertOptions,
    Source,
    camera_list,
    check_array,
    encode_cameras,
    segment_meta,
)
from data_tools.shards import Episode
from dit_policy.data import codecs

NAME = "lerobot"
SUPPORTED_VERSION = "v3.0"
DEFAULT_KEYS = {"state": "observation.state", "action": "action", "cameras": "*", "instruction": "task"}
IMAGE_PREFIX = "observation.images."
INFO = "meta/info.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
VISUAL_DTYPES = ("video", "image")
SEEK_AHEAD_S = 5.0  # an episode starting this far past the decoder's position is reached by seeking


@dataclass
class _Camera:
    key: str  # feature key, e.g. observation.images.top
    name: str  # camera name in the shards, e.g. top
    dtype: str  # video or image
    height: int
    width: int
    fps: float  # video frame rate (for the half-frame tolerance of the timestamp windows)


@dataclass
class _EpisodeRef:
    """One source episode: where its rows and frames are, and (after the check pass) its segments."""

    index: int
    length: int
    tasks: list[str]
    data_file: str  # relative to the dataset root
    videos: dict[str, tuple[str, float, float]] = field(default_factory=dict)  # key -> (file, from, to)
    instruction: str | None = None  # from an episode-level instruction column
    segments: list[tuple[int, int, str, str]] = field(default_factory=list)  # (start, end, task, instruction)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise ConvertError(path, None, "missing; is this a LeRobot dataset directory?")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConvertError(path, None, f"is not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise ConvertError(path, None, f"must hold a JSON object, got {type(data).__name__}")
    return data


def _schema(path: Path) -> pa.Schema:
    if not path.is_file():
        raise ConvertError(path, None, "missing")
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError) as e:
        raise ConvertError(path, None, f"is not a readable parquet file ({e})") from None


def _read_table(path: Path, columns: list[str], optional: tuple[str, ...] = ()) -> pa.Table:
    """`columns` (each required) plus whichever of `optional` the file has."""
    names = _schema(path).names
    for col in columns:
        if col not in names:
            raise ConvertError(path, col, f"column missing; the file has {names[:12]}")
    try:
        return pq.read_table(path, columns=list(dict.fromkeys(columns + [c for c in optional if c in names])))
    except (pa.ArrowException, OSError) as e:
        raise ConvertError(path, None, f"is not a readable parquet file ({e})") from None


def _vectors(path: Path, key: str, arr: pa.Array, dim: int, where=str) -> np.ndarray:
    """A numeric or (nested) list column of N rows -> (N, dim) numbers; `where(row)` names a row in errors."""
    n = len(arr)
    if arr.null_count:
        first = int(np.flatnonzero(pc.is_null(arr).to_numpy(zero_copy_only=False))[0])
        msg = f"{arr.null_count} of {n} rows are null, first {where(first)} (a ragged episode)"
        raise ConvertError(path, key, msg)
    values = arr
    while True:
        if values.null_count:
            raise ConvertError(path, key, "holds null values inside rows")
        if not (pa.types.is_list(values.type) or pa.types.is_large_list(values.type)
                or pa.types.is_fixed_size_list(values.type)):
            break
        lengths = pc.min_max(pc.list_value_length(values)).as_py()
        if lengths["min"] != lengths["max"]:
            raise ConvertError(path, key, f"rows hold {lengths['min']} to {lengths['max']} values; a feature "
                                          f"has one fixed shape")
        values = values.flatten()
    if not (pa.types.is_integer(values.type) or pa.types.is_floating(values.type)
            or pa.types.is_boolean(values.type)):
        raise ConvertError(path, key, f"expected numbers, got {arr.type}")
    flat = values.to_numpy(zero_copy_only=False)
    if flat.size != n * dim:
        raise ConvertError(path, key, f"rows hold {flat.size // max(n, 1)} values, meta/info.json says {dim}")
    return flat.reshape(n, dim)  # (N, dim)


def _names(feature: dict, dim: int) -> list[str] | None:
    """A feature's per-dimension names: a list, or a dict holding one list (LeRobot's {"motors": [...]})."""
    names = feature.get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == dim and all(isinstance(x, str) for x in names):
        return list(names)
    return None


def _image_size(info_path: Path, key: str, feature: dict) -> tuple[int, int]:
    shape, names = list(feature.get("shape") or []), feature.get("names")
    if len(shape) != 3:
        raise ConvertError(info_path, key, f"a camera feature needs shape [h, w, c], got {shape}")
    if isinstance(names, list) and "height" in names and "width" in names:
        return int(shape[names.index("height")]), int(shape[names.index("width")])
    if shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4):  # channels first
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


def _camera_name(key: str) -> str:
    name = key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key
    return name.replace(".", "_").replace("/", "_")


def _tasks_table(path: Path) -> dict[int, str]:
    """meta/tasks.parquet -> {task_index: task}. The task string is pandas' index: a column named `task`
    (or `__index_level_0__` when the index was unnamed)."""
    table = _read_table(path, ["task_index"], optional=("task", "__index_level_0__"))
    text = [c for c in ("task", "__index_level_0__") if c in table.column_names]
    if not text:
        raise ConvertError(path, "task", f"no task string column; the file has {table.column_names}")
    indices = table.column("task_index").to_pylist()
    return dict(zip(indices, table.column(text[0]).to_pylist()))


def _fill(template: str, path: Path, what: str, **fields) -> str:
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as e:
        raise ConvertError(path, what, f"template {template!r} cannot be filled ({e})") from None


class _VideoReader:
    """Decodes one camera's frames episode by episode; consecutive episodes of a file need no seek."""

    def __init__(self, root: Path, key: str):
        self.root, self.key = root, key
        self.file: str | None = None
        self.container = self.stream = self.frames = None
        self.pending = None  # the first frame past the previous window (it belongs to the next episode)
        self.consumed = -np.inf  # time of the last frame handed out or skipped

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
        self.container = self.file = None

    def _open(self, rel: str) -> None:
        import av

        self.close()
        self.container = av.open(str(self.root / rel))
        self.stream = self.container.streams.video[0]
        self.frames, self.pending, self.consumed = self.container.decode(self.stream), None, -np.inf
        self.file = rel

    def _seek(self, t: float) -> None:
        self.container.seek(int(max(t, 0.0) / self.stream.time_base), stream=self.stream, backward=True)
        self.frames, self.pending, self.consumed = self.container.decode(self.stream), None, -np.inf

    def read(self, rel: str, start: float, stop: float, length: int, half: float, episode: int) -> np.ndarray:
        """The frames with timestamps in [start, stop) (shifted by half a frame against rounding) as
        (length, h, w, 3) uint8; ConvertError naming the file if there are not exactly `length`."""
        import av

        lo, hi = start - half, stop - half
        out: list[np.ndarray] = []
        try:
            if rel != self.file:
                self._open(rel)
            ahead = self.pending.time if self.pending is not None else max(self.consumed, 0.0)
            if self.consumed >= lo or lo - ahead > SEEK_AHEAD_S:  # rewinding, or far ahead: seek
                self._seek(lo)
            while True:
                if self.pending is not None:
                    frame, self.pending = self.pending, None
                else:
                    frame = next(self.frames, None)
                if frame is None:
                    break
                if frame.time is None:
                    raise ConvertError(self.root / rel, self.key, "a video frame has no timestamp")
                if frame.time >= hi:
                    self.pending = frame
                    break
                self.consumed = frame.time
                if frame.time >= lo:
                    # (h, w, 3); threads=1: see dit_policy.data.codecs._h264_decode (no swscale thread pool
                    # left behind for forked processes to deadlock on)
                    out.append(frame.to_ndarray(format="rgb24", threads=1))
        except (av.error.FFmpegError, IndexError) as e:
            self.close()
            msg = f"does not decode ({type(e).__name__}: {e})"
            raise ConvertError(self.root / rel, self.key, msg) from None
        if len(out) != length:
            msg = (f"episode {episode}: {len(out)} video frames in [{start:.3f}, {stop:.3f}) s, the episode "
                   f"has {length} (a ragged episode)")
            raise ConvertError(self.root / rel, self.key, msg)
        return np.stack(out)  # (T, h, w, 3)


def _probe_video(path: Path, key: str, cam: _Camera, needed_s: float, fps: float) -> None:
    """Open `path`, check its frame size, and that it is long enough for the episodes that point into it."""
    import av

    if not path.is_file():
        raise ConvertError(path, key, "video file missing")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise ConvertError(path, key, "holds no video stream")
            stream = container.streams.video[0]
            h, w, frames = stream.codec_context.height, stream.codec_context.width, stream.frames
    except av.error.FFmpegError as e:
        raise ConvertError(path, key, f"cannot be opened as a video ({type(e).__name__}: {e})") from None
    if (h, w) != (cam.height, cam.width):
        raise ConvertError(path, key, f"frames are {h}x{w}, meta/info.json says {cam.height}x{cam.width}")
    if frames and frames < round(needed_s * fps):
        raise ConvertError(path, key, f"holds {frames} frames, the episodes need {round(needed_s * fps)} "
                                      f"(up to {needed_s:.3f} s at {fps:g} fps; a ragged episode)")


class _LeRobotSource:
    """The checked dataset; `episodes()` re-reads each data file once and decodes the videos in order."""

    def __init__(self, root: Path, opts: ConvertOptions):
        self.root, self.opts = root, opts
        keys = opts.key_map(DEFAULT_KEYS)
        info_path = root / INFO
        info = _read_json(info_path)
        version = info.get("codebase_version")
        if version != SUPPORTED_VERSION:
            msg = (f"found {version!r}; this converter reads LeRobot {SUPPORTED_VERSION} datasets only "
                   f"(convert older ones with lerobot's convert_dataset_v21_to_v30)")
            raise ConvertError(info_path, "codebase_version", msg)
        self.features = info.get("features")
        if not isinstance(self.features, dict):
            raise ConvertError(info_path, "features", "missing or not an object")
        for key, feature in self.features.items():
            if not isinstance(feature, dict):
                raise ConvertError(info_path, key, "a feature must be an object {dtype, shape, names}")
        fps = info.get("fps")
        if fps is None and opts.fps:
            fps = opts.fps
        elif opts.fps and fps != opts.fps:
            raise ConvertError(info_path, "fps", f"records {fps!r}; --fps {opts.fps:g} is only for sources "
                                                 f"that record none")
        if not isinstance(fps, (int, float)) or fps <= 0:
            raise ConvertError(info_path, "fps", f"needs a positive number, got {fps!r}")
        self.fps = float(fps)
        self.data_path = info.get("data_path")
        if not isinstance(self.data_path, str):
            raise ConvertError(info_path, "data_path", "missing")
        self.state_keys = self._vector_keys(info_path, "state", keys["state"])
        self.action_keys = self._vector_keys(info_path, "action", keys["action"])
        self.cameras = self._cameras(info_path, keys["cameras"])
        self.instruction_key = keys["instruction"] or "task"
        self.video_path = info.get("video_path")
        if any(c.dtype == "video" for c in self.cameras) and not isinstance(self.video_path, str):
            raise ConvertError(info_path, "video_path", "missing, but the dataset has video features")
        self.refs = self._episode_refs()
        if not self.refs:
            raise ConvertError(root / EPISODES_DIR, "episode_index", "the dataset holds no episodes")
        self.task_names = _tasks_table(root / TASKS) if (root / TASKS).exists() else None
        self.by_file: dict[str, list[_EpisodeRef]] = {}
        for ref in self.refs:
            self.by_file.setdefault(ref.data_file, []).append(ref)
        for rel, refs in self.by_file.items():  # the check pass: every row this conversion will read
            for ref, rows in zip(refs, self._rows(rel, refs, images=False)):
                ref.segments = self._segments(rel, ref, rows)
        self._probe_videos()
        self.robot_type = info.get("robot_type")
        self.resolved_keys = {
            "state": ",".join(self.state_keys),
            "action": ",".join(self.action_keys),
            "cameras": ",".join(c.key for c in self.cameras),
            "instruction": self.instruction_key,
        }

    def _vector_keys(self, info_path: Path, role: str, value: str) -> list[str]:
        keys = camera_list(value)
        if not keys:
            raise ConvertError(info_path, role, f"no {role} key given (--key {role}=FEATURE)")
        for key in keys:
            if key not in self.features:
                msg = f"no such feature for {role} (--key {role}=...); features: {sorted(self.features)}"
                raise ConvertError(info_path, key, msg)
            if self.features[key].get("dtype") in VISUAL_DTYPES + ("string",):
                raise ConvertError(info_path, key, f"is a {self.features[key]['dtype']} feature, not numbers")
        return keys

    def dims(self, keys: list[str]) -> list[int]:
        return [int(np.prod(self.features[k].get("shape") or [1])) for k in keys]

    def _cameras(self, info_path: Path, value: str) -> list[_Camera]:
        visual = [k for k, f in self.features.items() if f.get("dtype") in VISUAL_DTYPES]
        keys = visual if value.strip() == "*" else camera_list(value)
        cams: list[_Camera] = []
        for key in keys:
            feature = self.features.get(key)
            if not isinstance(feature, dict) or feature.get("dtype") not in VISUAL_DTYPES:
                raise ConvertError(info_path, key, f"is not a video or image feature; those are {visual}")
            h, w = _image_size(info_path, key, feature)
            try:
                codecs.check_encodable(self.opts.codec, h, w)
            except ValueError as e:
                raise ConvertError(info_path, key, f"cannot be written as {self.opts.codec}: {e}") from None
            video_fps = (feature.get("info") or {}).get("video.fps") or self.fps
            cams.append(_Camera(key, _camera_name(key), feature["dtype"], h, w, float(video_fps)))
        files = [codecs.file_name(c.name, self.opts.codec) for c in cams]
        if len(set(files)) != len(files):
            raise ConvertError(info_path, "cameras", f"camera names {[c.name for c in cams]} collide")
        return cams

    def _episode_refs(self) -> list[_EpisodeRef]:
        files = sorted((self.root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not files:
            raise ConvertError(self.root / EPISODES_DIR, None, "holds no chunk-XXX/file-XXX.parquet files")
        videos = [c.key for c in self.cameras if c.dtype == "video"]
        parts = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
        cols = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        cols += [f"videos/{k}/{part}" for k in videos for part in parts]
        ep_instr = self.instruction_key != "task" and self.instruction_key in _schema(files[0]).names
        refs: dict[int, _EpisodeRef] = {}
        for path in files:
            table = _read_table(path, cols + [self.instruction_key] * ep_instr, optional=("tasks",))
            for row in table.to_pylist():
                index = int(row["episode_index"])
                if index in refs:
                    raise ConvertError(path, "episode_index", f"episode {index} is listed twice")
                data = _fill(self.data_path, self.root / INFO, "data_path", episode_index=index,
                             chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
                ref = _EpisodeRef(index, int(row["length"]), list(row.get("tasks") or []), data)
                if ref.length < 1:
                    raise ConvertError(path, "length", f"episode {index} has length {ref.length}")
                for k in videos:
                    rel = _fill(self.video_path, self.root / INFO, "video_path", video_key=k,
                                episode_index=index, chunk_index=row[f"videos/{k}/chunk_index"],
                                file_index=row[f"videos/{k}/file_index"])
                    ref.videos[k] = (rel, float(row[f"videos/{k}/from_timestamp"]),
                                     float(row[f"videos/{k}/to_timestamp"]))
                if ep_instr:
                    value = row[self.instruction_key]
                    value = value[0] if isinstance(value, list) and value else value
                    if not isinstance(value, str):
                        raise ConvertError(path, self.instruction_key, f"episode {index}: expected a string, "
                                                                       f"got {value!r}")
                    ref.instruction = value
                refs[index] = ref
        ordered = [refs[i] for i in sorted(refs)]
        return ordered[: self.opts.limit] if self.opts.limit else ordered

    def _rows(self, rel: str, refs: list[_EpisodeRef], images: bool) -> list[dict]:
        """Per episode of `refs` (all in data file `rel`): state (T, S), action (T, A), task_index (T,) or
        None, instruction (T strings) or None, and with `images` the image columns (T structs each)."""
        path = self.root / rel
        names = _schema(path).names
        per_frame_instr = self.instruction_key != "task" and refs[0].instruction is None
        if per_frame_instr and self.instruction_key not in names:
            raise ConvertError(path, self.instruction_key, "instruction column found neither here nor in "
                                                           "meta/episodes")
        image_keys = [c.key for c in self.cameras if c.dtype == "image"] if images else []
        cols = ["episode_index", *self.state_keys, *self.action_keys, *image_keys]
        cols += [self.instruction_key] if per_frame_instr else []
        table = _read_table(path, cols, optional=("frame_index", "task_index"))
        episode = table.column("episode_index").to_numpy()
        order = np.argsort(episode, kind="stable")
        sorted_ep = episode[order]
        has_frames = "frame_index" in table.column_names
        frame_index = table.column("frame_index").to_numpy() if has_frames else None
        picks = []
        for ref in refs:
            rows = order[np.searchsorted(sorted_ep, ref.index, "left"):
                         np.searchsorted(sorted_ep, ref.index, "right")]
            if len(rows) != ref.length:
                msg = (f"episode {ref.index} has {len(rows)} rows, meta/episodes says length {ref.length} "
                       f"(a ragged episode)")
                raise ConvertError(path, "episode_index", msg)
            if has_frames:
                rows = rows[np.argsort(frame_index[rows], kind="stable")]
                if not np.array_equal(frame_index[rows], np.arange(ref.length)):
                    raise ConvertError(path, "frame_index", f"episode {ref.index}: frame_index is not "
                                                            f"0..{ref.length - 1}")
            picks.append(rows)
        sub = table.take(pa.array(np.concatenate(picks)))
        starts = np.cumsum([0] + [r.length for r in refs])

        def where(row: int) -> str:
            i = int(np.searchsorted(starts, row, "right")) - 1
            return f"episode {refs[i].index} frame {row - starts[i]}"

        arrays = {}
        for keys in (self.state_keys, self.action_keys):
            for key, dim in zip(keys, self.dims(keys)):
                arrays[key] = _vectors(path, key, sub.column(key).combine_chunks(), dim, where)  # (N, dim)
        tasks = sub.column("task_index").to_numpy() if "task_index" in sub.column_names else None
        instr = sub.column(self.instruction_key).to_pylist() if per_frame_instr else None
        out, start = [], 0
        for ref in refs:
            s = slice(start, start + ref.length)
            start += ref.length
            state = np.concatenate([arrays[k][s] for k in self.state_keys], axis=1)  # (T, S)
            action = np.concatenate([arrays[k][s] for k in self.action_keys], axis=1)  # (T, A)
            out.append({
                "state": check_array(path, ",".join(self.state_keys), state, 2, ref.length),
                "action": check_array(path, ",".join(self.action_keys), action, 2, ref.length),
                "task_index": None if tasks is None else tasks[s],
                "instruction": None if instr is None else instr[s],
                "images": {k: sub.column(k).slice(s.start, ref.length).to_pylist() for k in image_keys},
            })
        return out

    def _segments(self, rel: str, ref: _EpisodeRef, rows: dict) -> list[tuple[int, int, str, str]]:
        """Runs of equal (task, instruction) over the episode's frames."""
        path = self.root / rel
        if rows["task_index"] is not None:
            if self.task_names is None:
                raise ConvertError(self.root / TASKS, "task_index", "missing, but the data has task_index")
            unknown = sorted(set(np.unique(rows["task_index"]).tolist()) - set(self.task_names))
            if unknown:
                msg = f"episode {ref.index}: task_index {unknown[:5]} not in {TASKS}"
                raise ConvertError(path, "task_index", msg)
            tasks = [self.task_names[int(i)] for i in rows["task_index"]]
        elif ref.tasks:
            tasks = [ref.tasks[0]] * ref.length
        else:
            msg = f"episode {ref.index}: no task_index column and no tasks in {EPISODES_DIR}"
            raise ConvertError(path, "task_index", msg)
        if self.opts.instruction is not None:
            instructions = [self.opts.instruction] * ref.length
        elif rows["instruction"] is not None:
            instructions = rows["instruction"]
            if not all(isinstance(x, str) for x in instructions):
                raise ConvertError(path, self.instruction_key, f"episode {ref.index}: expected strings")
        else:
            instructions = [ref.instruction] * ref.length if ref.instruction is not None else tasks
        if ref.instruction is not None and self.opts.instruction is None:
            tasks = [tasks[0]] * ref.length  # an episode-level instruction: one segment
        segments, start = [], 0
        for t in range(1, ref.length + 1):
            if t == ref.length or (tasks[t], instructions[t]) != (tasks[start], instructions[start]):
                segments.append((start, t, tasks[start], instructions[start]))
                start = t
        return segments

    def _probe_videos(self) -> None:
        needed: dict[tuple[str, str], float] = {}
        for ref in self.refs:
            for key, (rel, _, stop) in ref.videos.items():
                needed[key, rel] = max(needed.get((key, rel), 0.0), stop)
        cams = {c.key: c for c in self.cameras}
        for (key, rel), stop in needed.items():
            _probe_video(self.root / rel, key, cams[key], stop, cams[key].fps)

    def _images(self, rel: str, cam: _Camera, structs: list, episode: int) -> np.ndarray:
        from PIL import Image

        path = self.root / rel
        frames = np.empty((len(structs), cam.height, cam.width, 3), np.uint8)  # (T, h, w, 3)
        for i, item in enumerate(structs):
            data = item.get("bytes") if isinstance(item, dict) else None
            if data is None and isinstance(item, dict) and item.get("path"):
                file = self.root / item["path"]
                data = file.read_bytes() if file.is_file() else None
            if data is None:
                raise ConvertError(path, cam.key, f"episode {episode} frame {i}: no image bytes")
            try:
                with Image.open(io.BytesIO(data)) as im:
                    image = np.asarray(im.convert("RGB"))
            except (OSError, SyntaxError, ValueError) as e:
                raise ConvertError(path, cam.key, f"episode {episode} frame {i}: image does not decode "
                                                  f"({e})") from None
            if image.shape[:2] != (cam.height, cam.width):
                msg = (f"episode {episode} frame {i} is {image.shape[0]}x{image.shape[1]}, meta/info.json "
                       f"says {cam.height}x{cam.width}")
                raise ConvertError(path, cam.key, msg)
            frames[i] = image
        return frames

    def episodes(self, dataset: str, embodiment: str) -> Iterator[Episode]:
        readers = {c.key: _VideoReader(self.root, c.key) for c in self.cameras if c.dtype == "video"}
        loaded: dict[int, dict] = {}
        try:
            for ref in self.refs:
                if ref.index not in loaded:  # first episode of its data file: read the file's rows once
                    refs = self.by_file[ref.data_file]
                    loaded = dict(zip([r.index for r in refs], self._rows(ref.data_file, refs, images=True)))
                rows = loaded.pop(ref.index)
                frames = {}
                for cam in self.cameras:
                    if cam.dtype == "video":
                        rel, start, stop = ref.videos[cam.key]
                        frames[cam.name] = readers[cam.key].read(rel, start, stop, ref.length, 0.5 / cam.fps,
                                                                 ref.index)
                    else:
                        structs = rows["images"][cam.key]
                        frames[cam.name] = self._images(ref.data_file, cam, structs, ref.index)
                segments = [{"start": s, "end": e, "instruction": instr} for s, e, _, instr in ref.segments]
                if len({seg[2] for seg in ref.segments}) > 1:  # several tasks: name each segment's
                    for seg, (_, _, task, _) in zip(segments, ref.segments):
                        seg["subtask"] = task
                meta = segment_meta(dataset, embodiment, ref.segments[0][2], segments, self.fps, ref.length,
                                    episode_index=ref.index)
                yield Episode(key=f"episode_{ref.index:06d}", meta=meta, state=rows["state"],
                              action=rows["action"], extras=encode_cameras(frames, self.opts.codec))
        finally:
            for reader in readers.values():
                reader.close()


def open_source(src: Path, opts: ConvertOptions) -> Source:
    """Open and check the LeRobot v3.0 dataset at `src` (see the module doc)."""
    src = Path(src)
    ds = _LeRobotSource(src, opts)
    robot = ds.robot_type if isinstance(ds.robot_type, str) and ds.robot_type else None
    name = opts.embodiment or robot or "lerobot"
    state_dims, action_dims = ds.dims(ds.state_keys), ds.dims(ds.action_keys)
    embodiment: dict = {"name": name, "state_dim": sum(state_dims), "action_dim": sum(action_dims)}
    for role, keys, dims in (("state", ds.state_keys, state_dims), ("action", ds.action_keys, action_dims)):
        names = [_names(ds.features[k], d) for k, d in zip(keys, dims)]
        if all(n is not None for n in names):
            embodiment[f"{role}_names"] = [x for n in names for x in n]
    embodiment.update(fps=ds.fps, action_space="unknown", cameras=[
        {"name": c.name, "height": c.height, "width": c.width, "codec": ds.opts.codec,
         "file": codecs.file_name(c.name, ds.opts.codec)} for c in ds.cameras])
    tasks: list[str] = []
    instructions: dict[str, dict[str, list[str]]] = {}
    for ref in ds.refs:
        for *_, task, instruction in ref.segments:
            if task not in instructions:
                tasks.append(task)
                instructions[task] = {"train": []}
            if instruction not in instructions[task]["train"]:
                instructions[task]["train"].append(instruction)
    dataset = f"lerobot_{src.resolve().name}"
    return Source(
        dataset=dataset,
        embodiment=embodiment,
        num_episodes=len(ds.refs),
        episodes=lambda: ds.episodes(dataset, name),
        tasks=tasks,
        instructions=instructions,
        provenance={"codebase_version": SUPPORTED_VERSION, "robot_type": ds.robot_type,
                    "key_map": ds.resolved_keys, "fps": ds.fps, "episodes_converted": len(ds.refs)},
    )
