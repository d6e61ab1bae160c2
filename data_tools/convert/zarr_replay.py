"""Diffusion Policy ReplayBuffer zarr stores -> episode shards.

The layout (Diffusion Policy's `ReplayBuffer`, e.g. `pusht_cchi_v7_replay.zarr`):

    data/<key>          (N, ...) every episode's frames back to back: action (N, A), state (N, S),
                        img (N, H, W, 3) uint8 (PushT stores float32 pixels in [0, 255]), keypoint, ...
    meta/episode_ends   (E,) int, cumulative exclusive ends: episode e is frames [ends[e-1], ends[e])

`src` is the store directory (zarr format 2, what Diffusion Policy writes, or 3) or a `.zarr.zip` file
(`ZipStore`). Either zarr 2 (>= 2.16) or zarr 3 reads it.

Key roles (`--key ROLE=KEY`), all under `data/` except `episode_ends`:

    state         comma-separated keys, concatenated in order (trailing dims flattened: keypoint (N, 9, 2)
                  gives 18 columns); default state
    action        default action
    cameras       comma-separated keys, (N, H, W, 3) or channel-first (N, 3, H, W); default img when the store
                  has it (a named camera must exist)
    instruction   a root-group attribute holding the instruction (default instruction)
    episode_ends  default meta/episode_ends

The task is the store's name without `.zarr`/`.zip`; the instruction is `opts.instruction`, else the
instruction attribute, else the task with underscores read as spaces. The embodiment is named `pusht` when the
store's name contains "pusht", else `zarr`; fps: `opts.fps`, else 10 (PushT's control rate).
"""

from __future__ import annotations

import math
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
    start,
)
from data_tools.shards import Episode
from dit_policy.data import codecs

NAME = "zarr"
DEFAULT_KEYS: dict[str, str] = {
    "state": "state",
    "action": "action",
    "cameras": "img",
    "instruction": "instruction",
    "episode_ends": "meta/episode_ends",
}
DEFAULT_FPS = 10.0
PUSHT_STATE_NAMES = {"state": ["agent_x", "agent_y", "block_x", "block_y", "block_angle"]}
PUSHT_ACTION_NAMES = ["target_x", "target_y"]


class _Store:
    """The opened root group (and the zip store to close, for `.zip` sources)."""

    def __init__(self, src: Path):
        import zarr

        self.zip = None
        try:
            if src.is_file():
                from zarr.storage import ZipStore

                self.zip = ZipStore(str(src), mode="r")
                self.root = zarr.open(self.zip, mode="r")
            else:
                self.root = zarr.open(str(src), mode="r")
        except Exception as e:  # zarr raises many types for "not a store"; report them as one
            self.close()
            why = f"{type(e).__name__}: {one_line(e)}"
            raise ConvertError(src, None, f"cannot be opened as zarr ({why})") from None
        if not isinstance(self.root, zarr.Group):
            self.close()
            raise ConvertError(src, None, "is a zarr array, expected a ReplayBuffer group (data/, meta/)")

    def array(self, src: Path, key: str):
        import zarr

        try:
            node = self.root[key]
        except KeyError:
            raise ConvertError(src, key, "missing") from None
        if not isinstance(node, zarr.Array):
            raise ConvertError(src, key, "is a group, expected an array")
        return node

    def close(self) -> None:
        if self.zip is not None:
            self.zip.close()
            self.zip = None


def _task(src: Path) -> str:
    name = src.name
    for suffix in (".zip", ".zarr"):
        name = name.removesuffix(suffix)
    return name or "zarr"


def _episode_ends(src: Path, ends, length: int, key: str) -> np.ndarray:
    ends = np.asarray(ends)  # (E,)
    if ends.ndim != 1 or ends.size == 0 or ends.dtype.kind not in "iu":
        raise ConvertError(src, key, f"expected a non-empty 1-D integer array, got {ends.dtype} {ends.shape}")
    ends = ends.astype(np.int64)
    if ends[0] <= 0 or (np.diff(ends) <= 0).any():
        bad = 0 if ends[0] <= 0 else int(np.argmax(np.diff(ends) <= 0)) + 1
        raise ConvertError(src, key, f"must be strictly increasing and positive, entry {bad} is {ends[bad]}")
    if ends[-1] != length:
        raise ConvertError(src, key, f"last end is {ends[-1]}, but the data arrays hold {length} frames")
    return ends


def open_source(src: Path, opts: ConvertOptions) -> Source:
    """Check the arrays' shapes and the episode ends (nothing else is read yet); return the lazy source."""
    import zarr

    src, keys, state_keys = start(src, opts, DEFAULT_KEYS)
    cameras = list(dict.fromkeys(camera_list(keys["cameras"])))  # each camera once
    store = _Store(src)
    try:
        if "data" not in store.root:
            raise ConvertError(src, "data", "missing (not a Diffusion Policy ReplayBuffer)")
        data_keys = set(store.root["data"].keys())
        if "cameras" not in opts.keys:  # default cameras: those the store has
            cameras = [c for c in cameras if c in data_keys]
        action = store.array(src, f"data/{keys['action']}")
        if len(action.shape) != 2:
            raise ConvertError(src, f"data/{keys['action']}", f"expected (N, A), got shape {action.shape}")
        length = action.shape[0]
        parts = []
        for key in state_keys:
            arr = store.array(src, f"data/{key}")
            if len(arr.shape) < 1 or arr.shape[0] != length:
                raise ConvertError(src, f"data/{key}", f"has {arr.shape[0] if arr.shape else 0} frames, "
                                   f"data/{keys['action']} {length}")
            parts.append((key, math.prod(arr.shape[1:])))
        sizes = {}
        for cam in cameras:
            arr = store.array(src, f"data/{cam}")
            h, w, _ = image_layout(src, f"data/{cam}", arr.shape)
            if arr.shape[0] != length:
                raise ConvertError(src, f"data/{cam}",
                                   f"has {arr.shape[0]} frames, data/{keys['action']} {length}")
            try:
                codecs.check_encodable(opts.codec, h, w)
            except ValueError as e:
                raise ValueError(f"camera {cam}: {e}") from None
            sizes[cam] = (h, w)
        ends = _episode_ends(src, store.array(src, keys["episode_ends"])[:], length, keys["episode_ends"])
        attr = store.root.attrs.get(keys["instruction"]) if keys["instruction"] else None
    finally:
        store.close()

    task = _task(src)
    instruction = opts.instruction or (str(attr).strip() if attr else "") or task.replace("_", " ")
    pusht = "pusht" in task.lower()
    starts = np.concatenate([[0], ends[:-1]])  # (E,)
    count = min(len(ends), opts.limit) if opts.limit else len(ends)
    action_dim = action.shape[1]
    embodiment = {
        "name": opts.embodiment or ("pusht" if pusht else "zarr"),
        "state_dim": sum(d for _, d in parts),
        "action_dim": action_dim,
        "state_names": column_names(parts, PUSHT_STATE_NAMES if pusht else None),
        "action_names": (PUSHT_ACTION_NAMES if pusht and action_dim == 2
                         else column_names([(keys["action"], action_dim)])),
        "fps": float(opts.fps or DEFAULT_FPS),
        "action_space": "abs_xy_target" if pusht and action_dim == 2 else "unknown",
        "cameras": [camera_spec(c, np.empty((0, *sizes[c], 3), np.uint8), opts.codec) for c in cameras],
    }
    provenance = {
        "zarr_version": zarr.__version__,
        "key_map": {**keys, "cameras": ",".join(cameras)},
        "source_episodes": len(ends),
        "source_frames": int(length),
    }

    def episodes() -> Iterator[Episode]:
        store = _Store(src)
        try:
            for e in range(count):
                start, end = int(starts[e]), int(ends[e])
                n = end - start
                akey = f"data/{keys['action']}"
                act = rows(src, akey, store.array(src, akey)[start:end], n)  # (T, A)
                state = np.concatenate([rows(src, f"data/{k}", store.array(src, f"data/{k}")[start:end], n)
                                        for k in state_keys], axis=1)  # (T, S)
                frames = {c: camera_frames(src, f"data/{c}", store.array(src, f"data/{c}")[start:end], n)
                          for c in cameras}  # {camera: (T, H, W, 3)}
                segments = [{"start": 0, "end": n, "instruction": instruction}]
                meta = segment_meta(task, embodiment["name"], task, segments, embodiment["fps"], n,
                                    episode=e, frames=[start, end])
                key = f"{task}__{e:06d}".replace(".", "_").replace("/", "_")
                yield Episode(key=key, meta=meta, state=state, action=act,
                              extras=encode_cameras(frames, opts.codec))
        finally:
            store.close()

    return Source(dataset=task, embodiment=embodiment, num_episodes=count, episodes=episodes, tasks=[task],
                  instructions={task: {"train": [instruction]}}, provenance=provenance)
