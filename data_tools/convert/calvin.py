"""CALVIN split directories (e.g. `task_D_D/training`) -> episode shards.

The layout (CALVIN's `dataset/README.md`):

    episode_XXXXXXX.npz             one file per frame (7-digit frame id), keys actions (7,),
                                    rel_actions (7,),
                                    robot_obs (15,), scene_obs (24,), rgb_static (200, 200, 3),
                                    rgb_gripper (84, 84, 3), depth_*, rgb_tactile (160, 120, 6), ...
    ep_start_end_ids.npy            (N, 2) inclusive [start, end] frame ids of the contiguous play recordings
    lang_annotations/auto_lang_ann.npy
                                    a pickled dict: info.indx [(start, end)] inclusive frame windows,
                                    language.ann [instruction], language.task [task id], language.emb

Only `auto_lang_ann.npy` is loaded with `allow_pickle=True` (it is a pickled dict, so convert only CALVIN
files you trust); the per-frame files are read with pickling off.

Key roles (`--key ROLE=KEY`):

    state        comma-separated per-frame keys, concatenated in order; default robot_obs
    action       default rel_actions (`actions` are absolute TCP poses)
    cameras      comma-separated per-frame keys; default rgb_static,rgb_gripper
    instruction  the annotation file, relative to the split directory;
                 default lang_annotations/auto_lang_ann.npy
    mode         lang (default): every language annotation window becomes one episode with one segment, the
                 language-annotated data CALVIN policies train on (frames shared by overlapping windows are
                 written once per window).
                 play: every ep_start_end_ids recording becomes episodes (cut into pieces of at most `chunk`
                 frames) whose segments tile [0, length): annotation windows keep their instruction and the
                 frames no annotation covers get instruction "" (the stream trains on every segment, so these
                 become windows conditioned on the empty instruction). Where windows overlap, the later one
                 starts after the earlier one ends (a window ends where its task is completed), and a window
                 wholly inside an earlier one is dropped; the counts go into the provenance. Without an
                 annotation file every frame gets "".
    chunk        play mode: the most frames per episode (default 1000; 0 = whole recordings, which run to tens
                 of thousands of frames in CALVIN); a segment cut by a chunk boundary keeps its instruction
                 on both sides.

`opts.instruction` replaces every instruction (play mode: one segment per episode). fps: `opts.fps`, else 30
(CALVIN's control rate).
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_tools.convert.common import (
    ConvertError,
    ConvertOptions,
    Source,
    camera_frames,
    camera_list,
    camera_spec,
    column_names,
    encode_cameras,
    image_layout,
    one_line,
    rows,
    segment_meta,
)
from data_tools.shards import Episode
from dit_policy.data import codecs

NAME = "calvin"
DEFAULT_KEYS: dict[str, str] = {
    "state": "robot_obs",
    "action": "rel_actions",
    "cameras": "rgb_static,rgb_gripper",
    "instruction": "lang_annotations/auto_lang_ann.npy",
    "mode": "lang",
    "chunk": "1000",
}
MODES = ("lang", "play")
DEFAULT_FPS = 30.0
FRAME = "episode_{:07d}.npz"
EPISODES_FILE = "ep_start_end_ids.npy"
_XYZ_EULER = ["x", "y", "z", "rx", "ry", "rz"]
STATE_NAMES = {
    "robot_obs": [f"tcp_{a}" for a in _XYZ_EULER] + ["gripper_width"] + [f"joint_{i}" for i in range(7)]
    + ["gripper_action"],
    "scene_obs": ["sliding_door", "drawer", "button", "switch", "lightbulb", "green_light"]
    + [f"{b}_block_{a}" for b in ("red", "blue", "pink") for a in _XYZ_EULER],
}
ACTION_NAMES = {
    "rel_actions": [f"delta_{a}" for a in _XYZ_EULER] + ["gripper"],
    "actions": [f"tcp_{a}" for a in _XYZ_EULER] + ["gripper"],
}
ACTION_SPACE = {"rel_actions": "delta_eef_xyz_euler+gripper", "actions": "abs_eef_xyz_euler+gripper"}


def _ranges(path: Path, key: str, value) -> np.ndarray:
    """Inclusive [start, end] frame ranges as int64 (N, 2); else ConvertError naming path and key."""
    try:
        a = np.asarray(value)
    except ValueError as e:
        raise ConvertError(path, key, f"is not an (N, 2) array of frame ids ({one_line(e)})") from None
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] == 0 or a.dtype.kind not in "iu":
        raise ConvertError(path, key, f"expected non-empty (N, 2) integer frame ids, got {a.dtype} {a.shape}")
    a = a.astype(np.int64)
    bad = np.flatnonzero((a[:, 1] < a[:, 0]) | (a[:, 0] < 0))
    if bad.size:
        raise ConvertError(path, key, f"entry {bad[0]} {a[bad[0]].tolist()} is not a [start, end] range")
    return a


def _load_annotations(path: Path) -> tuple[np.ndarray, list[str], list[str]]:
    """auto_lang_ann.npy -> windows (N, 2) inclusive, instructions [N], task ids [N]."""
    try:
        ann = np.load(path, allow_pickle=True).item()  # a pickled dict: the one file read with pickling on
    except FileNotFoundError:
        raise ConvertError(path, None, "missing (--key mode=play converts unannotated play data)") from None
    except (OSError, ValueError, EOFError) as e:
        raise ConvertError(path, None, f"cannot be read as CALVIN annotations ({one_line(e)})") from None
    try:
        indx, texts, tasks = ann["info"]["indx"], ann["language"]["ann"], ann["language"]["task"]
    except (KeyError, TypeError, IndexError) as e:
        raise ConvertError(path, f"{e}", "missing (expected info.indx, language.ann/task)") from None
    windows = _ranges(path, "info.indx", indx)
    if not len(windows) == len(texts) == len(tasks):
        raise ConvertError(path, "language.ann", f"{len(texts)} instructions and {len(tasks)} tasks for "
                           f"{len(windows)} info.indx windows")
    return windows, [str(t).strip() for t in texts], [str(t) for t in tasks]


def _read_frame(src: Path, frame: int, keys: list[str],
                ref: dict[str, tuple] | None) -> dict[str, np.ndarray]:
    """The arrays `keys` of one frame file (checked against the first frame's shapes `ref`)."""
    path = src / FRAME.format(frame)
    try:
        with np.load(path, allow_pickle=False) as f:
            out = {}
            for key in keys:
                if key not in f.files:
                    raise ConvertError(path, key, "missing")
                a = f[key]
                if ref is not None and a.shape != ref[key]:
                    raise ConvertError(path, key, f"shape {a.shape}, expected {ref[key]} (the first frame's)")
                out[key] = a
            return out
    except ConvertError:
        raise
    except FileNotFoundError:
        raise ConvertError(path, None, "missing") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ConvertError(path, None, f"cannot be read as an .npz frame ({one_line(e)})") from None


def _tile(length: int, offset: int, windows: list[tuple[int, int, str, str]], stats: dict) -> list[dict]:
    """Segments tiling [0, length) of a recording starting at frame `offset` from annotation windows
    [(start, end inclusive, instruction, task)] inside it; uncovered frames get instruction ""."""
    segments: list[dict] = []
    cursor = 0
    for start, end, text, task in sorted(windows):
        a, b = max(start - offset, cursor), end - offset + 1
        if b <= a:
            stats["dropped"] += 1  # wholly inside an earlier window
            continue
        stats["trimmed"] += a > start - offset
        if a > cursor:
            segments.append({"start": cursor, "end": a, "instruction": ""})
        segments.append({"start": a, "end": b, "instruction": text, "subtask": task})
        cursor = b
    if cursor < length:
        segments.append({"start": cursor, "end": length, "instruction": ""})
    return segments


def _pieces(length: int, chunk: int, segments: list[dict]) -> list[tuple[int, int, list[dict]]]:
    """Cut [0, length) into pieces of at most `chunk` frames: [(start, end, segments relative to start)]."""
    step = chunk if chunk > 0 else length
    out = []
    for p0 in range(0, length, step):
        p1 = min(p0 + step, length)
        segs = [{**s, "start": max(s["start"], p0) - p0, "end": min(s["end"], p1) - p0}
                for s in segments if s["start"] < p1 and s["end"] > p0]
        out.append((p0, p1, segs))
    return out


def open_source(src: Path, opts: ConvertOptions) -> Source:
    """Check the index files, that every needed frame file exists and the first frame's keys; return the
    lazy source (frames are read, and checked against the first frame's shapes, as episodes are written)."""
    src = Path(src)
    if not src.is_dir():
        raise ConvertError(src, None, "is not a CALVIN split directory")
    keys = opts.key_map(DEFAULT_KEYS)
    mode = keys["mode"]
    if mode not in MODES:
        raise ValueError(f"--key mode={mode!r}: expected one of {list(MODES)}")
    try:
        chunk = int(keys["chunk"])
    except ValueError:
        raise ValueError(f"--key chunk={keys['chunk']!r}: expected a whole number of frames") from None
    if chunk < 0:
        raise ValueError(f"--key chunk={chunk}: expected >= 0")
    state_keys = camera_list(keys["state"])
    cameras = list(dict.fromkeys(camera_list(keys["cameras"])))  # each camera once
    if not state_keys:
        raise ValueError("--key state= needs at least one per-frame key")
    ann_path = Path(keys["instruction"])
    ann_path = ann_path if ann_path.is_absolute() else src / ann_path
    ep_path = src / EPISODES_FILE

    recordings = None
    if ep_path.is_file() or mode == "play":
        try:
            recordings = _ranges(ep_path, None, np.load(ep_path, allow_pickle=False))  # (N, 2)
        except ConvertError:
            raise
        except FileNotFoundError:
            raise ConvertError(ep_path, None, "missing (play mode needs the recordings' frames)") from None
        except (OSError, ValueError) as e:
            raise ConvertError(ep_path, None, f"cannot be read ({one_line(e)})") from None
    if mode == "lang" or ann_path.is_file() or "instruction" in opts.keys:
        windows, texts, tasks_of = _load_annotations(ann_path)
    else:
        windows, texts, tasks_of = np.zeros((0, 2), np.int64), [], []
    if recordings is not None:  # every window must lie inside one recording
        inside = ((windows[:, None, 0] >= recordings[None, :, 0])
                  & (windows[:, None, 1] <= recordings[None, :, 1]))  # (windows, recordings)
        outside = np.flatnonzero(~inside.any(axis=1))
        if outside.size:
            i = int(outside[0])
            raise ConvertError(ann_path, "info.indx", f"window {i} {windows[i].tolist()} lies in no "
                               f"{EPISODES_FILE} recording")
    if opts.instruction:
        texts = [opts.instruction] * len(texts)

    # plan the episodes: (key, first frame id, last frame id inclusive, task, segments, extra meta)
    plan: list[tuple[str, int, int, str, list[dict], dict]] = []
    overlap = {"trimmed": 0, "dropped": 0}
    if mode == "lang":
        for i, (start, end) in enumerate(windows.tolist()):
            segments = [{"start": 0, "end": end - start + 1, "instruction": texts[i], "subtask": tasks_of[i]}]
            plan.append((f"lang__{i:06d}", start, end, tasks_of[i], segments, {"annotation": i}))
    else:
        for r0, r1 in recordings.tolist():
            length = r1 - r0 + 1
            if opts.instruction:
                segments = [{"start": 0, "end": length, "instruction": opts.instruction}]
            else:
                inner = [(int(s), int(e), texts[i], tasks_of[i]) for i, (s, e) in enumerate(windows.tolist())
                         if s >= r0 and e <= r1]
                segments = _tile(length, r0, inner, overlap)
            for p0, p1, segs in _pieces(length, chunk, segments):
                plan.append((f"play__{r0 + p0:07d}_{r0 + p1 - 1:07d}", r0 + p0, r0 + p1 - 1, "play", segs,
                             {"recording": [r0, r1]}))
    if opts.limit:
        plan = plan[: opts.limit]
    if not plan:
        raise ConvertError(ann_path, "info.indx", "holds no annotation windows")

    present = {e.name for e in os.scandir(src)}
    for _, f0, f1, *_ in plan:
        for frame in range(f0, f1 + 1):
            if FRAME.format(frame) not in present:
                raise ConvertError(src / FRAME.format(frame), None, "missing")
    frame_keys = list(dict.fromkeys([*state_keys, keys["action"], *cameras]))
    first = _read_frame(src, plan[0][1], frame_keys, None)
    ref = {k: first[k].shape for k in frame_keys}
    first_file = src / FRAME.format(plan[0][1])
    parts = [(k, rows(first_file, k, first[k][None]).shape[1]) for k in state_keys]
    action_dim = rows(first_file, keys["action"], first[keys["action"]][None]).shape[1]
    sizes = {}
    for cam in cameras:
        h, w, _ = image_layout(first_file, cam, (1, *ref[cam]))
        try:
            codecs.check_encodable(opts.codec, h, w)
        except ValueError as e:
            raise ValueError(f"camera {cam}: {e}") from None
        sizes[cam] = (h, w)

    name = opts.embodiment or "calvin_franka"
    fps = float(opts.fps or DEFAULT_FPS)
    embodiment = {
        "name": name,
        "state_dim": sum(d for _, d in parts),
        "action_dim": action_dim,
        "state_names": column_names(parts, STATE_NAMES),
        "action_names": column_names([(keys["action"], action_dim)], ACTION_NAMES),
        "fps": fps,
        "action_space": ACTION_SPACE.get(keys["action"], "unknown"),
        "cameras": [camera_spec(c, np.empty((0, *sizes[c], 3), np.uint8), opts.codec) for c in cameras],
    }
    dataset = "calvin_" + "_".join(p for p in (src.resolve().parent.name, src.resolve().name) if p)
    instructions: dict[str, dict[str, list[str]]] = {}
    for *_, segments, _ in plan:
        for s in segments:
            task = s.get("subtask", "play")
            seen = instructions.setdefault(task, {"train": []})["train"]
            if s["instruction"] not in seen and (s["instruction"] or task == "play"):
                seen.append(s["instruction"])
    tasks = [t for t in instructions if t != "play"] or ["play"]
    instructions = {t: instructions[t] for t in tasks}
    provenance = {
        "key_map": {**keys, "cameras": ",".join(cameras)},
        "mode": mode,
        "annotations": len(windows),
        "recordings": None if recordings is None else len(recordings),
        **({"overlapping_annotations": overlap} if mode == "play" else {}),
    }

    def episodes() -> Iterator[Episode]:
        for key, f0, f1, task, segments, extra in plan:
            frames = [_read_frame(src, f, frame_keys, ref) for f in range(f0, f1 + 1)]
            n = len(frames)
            where = src / f"{FRAME.format(f0)}..{FRAME.format(f1)}"
            stacked = {k: np.stack([f[k] for f in frames]) for k in frame_keys}  # {key: (T, ...)}
            state = np.concatenate([rows(where, k, stacked[k], n) for k in state_keys], axis=1)  # (T, S)
            action = rows(where, keys["action"], stacked[keys["action"]], n)  # (T, A)
            images = {c: camera_frames(where, c, stacked[c], n) for c in cameras}  # {camera: (T, H, W, 3)}
            meta = segment_meta(dataset, name, task, segments, fps, n, source_frames=[f0, f1], **extra)
            yield Episode(key=key, meta=meta, state=state, action=action,
                          extras=encode_cameras(images, opts.codec))

    return Source(dataset=dataset, embodiment=embodiment, num_episodes=len(plan), episodes=episodes,
                  tasks=tasks, instructions=instructions, provenance=provenance)
