"""RLDS episodes (Open X-Embodiment's TFDS TFRecord files) -> episode shards, without TensorFlow.

The layout (what `tfds` writes for an RLDS dataset, e.g. `bridge/1.0.0/`):

    <name>-train.tfrecord-00000-of-01024, ...   TFRecord files: one record = one episode, a tf.train.Example
    features.json, dataset_info.json            TFDS metadata (not needed here: shapes come from the records)

An episode's Example holds the steps as flattened lists: `steps/action` is a float list of T*A values,
`steps/observation/<camera>` a bytes list of T encoded (JPEG/PNG) frames, `steps/language_instruction` T
strings, `steps/is_first` T ints. T is the length of `steps/is_first` (or of the instruction list); every other
step key must hold a multiple of T values (its per-step dim), else the episode is ragged and named.

TFRecord framing is read here (8-byte length, masked CRC-32C of the length, the record, masked CRC-32C of the
record) and both checksums are verified: a flipped or torn record fails with its file, record index and byte
offset. The records are parsed with the `tfrecord` package's tf.Example protobuf (pure Python, no TF).

Key roles (`--key ROLE=KEY`):

    state         comma-separated step keys, concatenated in order; default steps/observation/state
    action        default steps/action
    cameras       comma-separated step keys of encoded frames; default steps/observation/image and
                  steps/observation/wrist_image, those present (a named camera must exist); the camera is
                  named by the key's last part
    instruction   per-step strings; default steps/language_instruction (a change within an episode starts a
                  new segment)
    is_first      the per-step key that gives T; default steps/is_first

`src` is a directory (its `*.tfrecord*` files, recursively, in name order) or one TFRecord file. The task is
the instruction (one task per distinct instruction); the dataset and embodiment are named after the directory.
The LeRobot-ported OXE datasets are the other route: `dit-data convert lerobot`.
"""

from __future__ import annotations

import io
import struct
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
    one_line,
    rows,
    segment_meta,
    start,
)
from data_tools.shards import Episode
from dit_policy.data import codecs

NAME = "rlds"
DEFAULT_KEYS: dict[str, str] = {
    "state": "steps/observation/state",
    "action": "steps/action",
    "cameras": "steps/observation/image,steps/observation/wrist_image",
    "instruction": "steps/language_instruction",
    "is_first": "steps/is_first",
}
DEFAULT_FPS = 10.0  # most OXE datasets record 3-15 Hz and TFDS does not store it: --fps says
_MASK_DELTA = 0xA282EAD8


def _masked_crc(data: bytes) -> int:
    import crc32c

    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def _records(path: Path, check_data: bool = True) -> Iterator[tuple[int, int, bytes | None]]:
    """(index, byte offset, record bytes) of every record of a TFRecord file, both CRCs checked (with
    check_data=False the records are skipped, not read: a quick count that still checks the framing)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        index = 0
        while True:
            offset = f.tell()
            head = f.read(12)
            if not head:
                return
            where = f"record {index} at byte {offset}"
            if len(head) < 12:
                raise ConvertError(path, None, f"{where} is torn: {len(head)} of its 12 header bytes")
            length, length_crc = struct.unpack("<QI", head)
            if _masked_crc(head[:8]) != length_crc:
                raise ConvertError(path, None, f"{where} is corrupt: its length CRC does not match")
            if offset + 12 + length + 4 > size:
                raise ConvertError(path, None, f"{where} is torn: {length} bytes announced, the file ends first")
            if check_data:
                data = f.read(length)
                (data_crc,) = struct.unpack("<I", f.read(4))
                if _masked_crc(data) != data_crc:
                    raise ConvertError(path, None, f"{where} is corrupt: its data CRC does not match")
                yield index, offset, data
            else:
                f.seek(length + 4, io.SEEK_CUR)
                yield index, offset, None
            index += 1


def _features(path: Path, index: int, data: bytes) -> dict[str, list]:
    """A record's tf.train.Example as {key: python list of its values}."""
    from google.protobuf.message import DecodeError
    from tfrecord import example_pb2

    try:
        example = example_pb2.Example.FromString(data)
    except DecodeError as e:
        raise ConvertError(path, None, f"record {index} is not a tf.train.Example ({one_line(e)})") from None
    out = {}
    for key, feature in example.features.feature.items():
        kind = feature.WhichOneof("kind")
        out[key] = list(getattr(feature, kind).value) if kind else []
    return out


def _length(path: Path, index: int, feats: dict[str, list], keys: dict[str, str]) -> int:
    for key in (keys["is_first"], keys["instruction"]):
        if key and key in feats and feats[key]:
            return len(feats[key])
    raise ConvertError(path, keys["is_first"], f"record {index}: missing, and so is {keys['instruction']}: "
                       "cannot tell the episode length (name the per-step key with --key is_first=...)")


def _per_step(path: Path, index: int, feats: dict[str, list], key: str, length: int) -> np.ndarray:
    """A flattened float step key -> (T, D) float32."""
    if key not in feats:
        raise ConvertError(path, key, f"record {index}: missing (present: {sorted(feats)[:12]})")
    values = np.asarray(feats[key], dtype=np.float64)
    if values.size == 0 or values.size % length:
        raise ConvertError(path, key, f"record {index}: {values.size} values for {length} steps (a ragged episode)")
    return rows(path, key, values.reshape(length, -1), length)  # (T, D)


def _frames(path: Path, index: int, feats: dict[str, list], key: str, length: int) -> np.ndarray:
    """T encoded frames -> (T, H, W, 3) uint8."""
    from PIL import Image

    encoded = feats.get(key, [])
    if len(encoded) != length:
        raise ConvertError(path, key, f"record {index}: {len(encoded)} frames for {length} steps")
    try:
        frames = np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in encoded])
    except (OSError, ValueError) as e:  # PIL's word for undecodable bytes, or frames of different sizes
        raise ConvertError(path, key, f"record {index}: frames do not decode ({one_line(e)})") from None
    return camera_frames(path, key, frames, length)


def _segments(texts: list[str], fallback: str) -> list[dict]:
    """Runs of equal per-step instructions -> [{start, end, instruction}] tiling [0, T)."""
    texts = [t or fallback for t in texts]
    out: list[dict] = []
    for i, text in enumerate(texts):
        if out and out[-1]["instruction"] == text:
            out[-1]["end"] = i + 1
        else:
            out.append({"start": i, "end": i + 1, "instruction": text})
    return out


def _files(src: Path) -> list[Path]:
    files = sorted(p for p in src.rglob("*.tfrecord*") if p.is_file()) if src.is_dir() else [src]
    if not files:
        raise ConvertError(src, None, "holds no *.tfrecord* files (an RLDS / TFDS dataset directory)")
    return files


def open_source(src: Path, opts: ConvertOptions) -> Source:
    """Check every file's framing and the first episode's keys and shapes; return the lazy source."""
    import tfrecord

    src, keys, state_keys = start(src, opts, DEFAULT_KEYS, "step key")
    files = _files(src)
    per_file = [sum(1 for _ in _records(path, check_data=False)) for path in files]  # framing checked
    total = sum(per_file)
    if not total:
        raise ConvertError(src, None, "holds no records")
    path0 = files[next(i for i, n in enumerate(per_file) if n)]  # the first file with a record
    index0, _, data0 = next(_records(path0))
    first = _features(path0, index0, data0)
    length0 = _length(path0, index0, first, keys)
    cameras = list(dict.fromkeys(camera_list(keys["cameras"])))
    if "cameras" not in opts.keys:  # default cameras: those the dataset has
        cameras = [c for c in cameras if c in first]
    sizes = {}
    for cam in cameras:
        h, w = _frames(path0, index0, first, cam, length0).shape[1:3]
        try:
            codecs.check_encodable(opts.codec, h, w)
        except ValueError as e:
            raise ValueError(f"camera {cam}: {e}") from None
        sizes[cam] = (h, w)
    parts = [(k, _per_step(path0, index0, first, k, length0).shape[1]) for k in state_keys]
    action_dim = _per_step(path0, index0, first, keys["action"], length0).shape[1]
    name = (src if src.is_dir() else src.parent).name or "rlds"
    fallback = opts.instruction or name.replace("_", " ")
    cam_names = [c.rsplit("/", 1)[-1] for c in cameras]
    if len(set(cam_names)) != len(cam_names):
        raise ValueError(f"cameras {cameras} share a last key part; rename with distinct keys")
    embodiment = {
        "name": opts.embodiment or name,
        "state_dim": sum(d for _, d in parts),
        "action_dim": action_dim,
        "state_names": column_names([(k.rsplit("/", 1)[-1], d) for k, d in parts]),
        "action_names": column_names([("action", action_dim)]),
        "fps": float(opts.fps or DEFAULT_FPS),
        "action_space": "unknown",
        "cameras": [camera_spec(n, np.empty((0, *sizes[c], 3), np.uint8), opts.codec)
                    for n, c in zip(cam_names, cameras)],
    }
    count = min(total, opts.limit) if opts.limit else total
    tasks: list[str] = []  # filled while the episodes stream: write_dataset reads them at the end
    instructions: dict[str, dict[str, list[str]]] = {}
    provenance = {"tfrecord_version": getattr(tfrecord, "__version__", "?"),
                  "key_map": {**keys, "cameras": ",".join(cameras)}, "source_files": len(files),
                  "source_episodes": total}

    def episodes() -> Iterator[Episode]:
        done = 0
        for path in files:
            for index, _, data in _records(path):
                if done == count:
                    return
                feats = _features(path, index, data)
                n = _length(path, index, feats, keys)
                state = np.concatenate([_per_step(path, index, feats, k, n) for k in state_keys], axis=1)  # (T, S)
                action = _per_step(path, index, feats, keys["action"], n)  # (T, A)
                if state.shape[1] != embodiment["state_dim"] or action.shape[1] != action_dim:
                    raise ConvertError(path, None, f"record {index}: state/action dims {state.shape[1]}/"
                                       f"{action.shape[1]}, the first episode's {embodiment['state_dim']}/{action_dim}")
                frames = {cam_name: _frames(path, index, feats, c, n) for cam_name, c in zip(cam_names, cameras)}
                texts = [b.decode("utf-8", "replace").strip() for b in feats.get(keys["instruction"], [])]
                if opts.instruction:
                    texts = [opts.instruction] * n
                segments = _segments(texts if len(texts) == n else [fallback] * n, fallback)
                for seg in segments:
                    task = seg["instruction"]
                    if task not in instructions:
                        tasks.append(task)
                        instructions[task] = {"train": [task]}
                meta = segment_meta(name, embodiment["name"], segments[0]["instruction"], segments,
                                    embodiment["fps"], n, file=path.name, record=index)
                yield Episode(key=f"{path.name}__{index:06d}".replace(".", "_"), meta=meta, state=state,
                              action=action, extras=encode_cameras(frames, opts.codec))
                done += 1

    return Source(dataset=name, embodiment=embodiment, num_episodes=count, episodes=episodes, tasks=tasks,
                  instructions=instructions, provenance=provenance)
