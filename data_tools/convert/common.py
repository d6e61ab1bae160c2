"""What every converter shares: the error type, the options, the key map and the `Source` it returns.

A converter module (`lerobot`, `hdf5`, `zarr_replay`, `calvin`) defines

    NAME: str                      the format name on the command line
    DEFAULT_KEYS: dict[str, str]   role -> key in the source (e.g. {"state": "observation.state"})
    def open_source(src: Path, opts: ConvertOptions) -> Source

`open_source` checks the layout up front (a missing key, a ragged episode and a wrong version fail before any
shard is written) and returns a `Source` whose `episodes()` yields `shards.Episode`s lazily. `convert()` in
`data_tools.convert` writes them with `shards.write_dataset`, which builds the dataset in a temporary
directory, so a source that turns out malformed half-way never leaves half a dataset behind.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_tools.shards import Episode
from dit_policy.data import codecs


class ConvertError(ValueError):
    """A malformed source. The message is one line naming the file and the key."""

    def __init__(self, path: str | Path, key: str | None, msg: str):
        where = f"{path}" + (f" [{key}]" if key else "")
        super().__init__(f"{where}: {msg}")


@dataclass
class ConvertOptions:
    """Options every converter understands.

    Args:
        embodiment: embodiment name written to the manifest (default: the format's own guess).
        keys: role -> source key overrides of the format's DEFAULT_KEYS (`--key state=observation.state`).
            The roles are `state`, `action`, `cameras` (comma-separated source keys) and `instruction`;
            a format may add its own.
        instruction: one instruction for every episode, overriding what the source says.
        codec: camera frame codec (`dit_policy.data.codecs`): h264 (small), jpeg, png (lossless).
        fps: control rate, when the source does not record one.
        limit: convert only the first N episodes (0 = all).
    """

    embodiment: str | None = None
    keys: dict[str, str] = field(default_factory=dict)
    instruction: str | None = None
    codec: str = codecs.DEFAULT_CODEC
    fps: float | None = None
    limit: int = 0

    def key_map(self, defaults: Mapping[str, str]) -> dict[str, str]:
        """The format's defaults with the user's overrides; an unknown role is an error."""
        unknown = sorted(set(self.keys) - set(defaults))
        if unknown:
            raise ValueError(f"unknown key role(s) {unknown}; this format knows {sorted(defaults)}")
        return {**defaults, **self.keys}


def parse_key_overrides(pairs: Sequence[str]) -> dict[str, str]:
    """`["state=observation.state", "cameras=a,b"]` -> {"state": "observation.state", "cameras": "a,b"}."""
    out: dict[str, str] = {}
    for pair in pairs:
        role, sep, key = pair.partition("=")
        if not sep or not role.strip():
            raise ValueError(f"--key expects ROLE=SOURCE_KEY, got {pair!r}")
        out[role.strip()] = key.strip()
    return out


def start(src: str | Path, opts: ConvertOptions, defaults: Mapping[str, str],
          unit: str = "data key") -> tuple[Path, dict[str, str], list[str]]:
    """What `open_source` starts with: (src as a Path, the key map, the state keys), after checking that the
    source exists and `--key state=` names at least one `unit`."""
    src = Path(src)
    if not src.exists():
        raise ConvertError(src, None, "does not exist")
    keys = opts.key_map(defaults)
    state_keys = camera_list(keys["state"])
    if not state_keys:
        raise ValueError(f"--key state= needs at least one {unit}")
    return src, keys, state_keys


def camera_list(value: str | None) -> list[str]:
    """A comma-separated key-map value -> its names (empty string or None -> no cameras)."""
    return [c.strip() for c in (value or "").split(",") if c.strip()]


@dataclass
class Source:
    """An opened, checked source dataset.

    Args:
        dataset: dataset name for the manifest.
        embodiment: the embodiment spec (name, state_dim, action_dim, fps, cameras, ... as `generate` writes).
        num_episodes: how many episodes `episodes()` yields (for the progress bar).
        episodes: yields one `Episode` per source episode, in source order.
        tasks: task names, in first-seen order.
        instructions: task -> {"train": [instructions seen for it]}.
        provenance: where the data came from (format, version, source path, key map, ...).
    """

    dataset: str
    embodiment: dict
    num_episodes: int
    episodes: Callable[[], Iterator[Episode]]
    tasks: list[str]
    instructions: dict[str, dict[str, list[str]]]
    provenance: dict


def camera_spec(name: str, frames: np.ndarray, codec: str) -> dict:
    """The manifest entry of one camera from its frames (T, H, W, 3) uint8."""
    return {"name": name, "height": int(frames.shape[1]), "width": int(frames.shape[2]), "codec": codec,
            "file": codecs.file_name(name, codec)}


def encode_cameras(frames: Mapping[str, np.ndarray], codec: str) -> dict[str, bytes]:
    """{camera: (T, H, W, 3) uint8} -> the episode's extra files {"<camera>.<ext>": bytes}."""
    return {codecs.file_name(name, codec): codecs.encode_frames(np.ascontiguousarray(f), codec)
            for name, f in frames.items()}


def segment_meta(dataset: str, embodiment: str, task: str, segments: list[dict], fps: float,
                 length: int, **extra) -> dict:
    """Episode meta in the shards' format; `segments` are [{start, end, instruction}] tiling [0, length)."""
    first = segments[0]["instruction"] if segments else ""
    return {"dataset": dataset, "embodiment": embodiment, "task": task, "instruction": first,
            "segments": segments, "fps": fps, "length": length, **extra}


def check_array(path: str | Path, key: str, array: np.ndarray, ndim: int, length: int | None = None,
                as_float: bool = True) -> np.ndarray:
    """`array` with `ndim` dims (and `length` rows), as finite float32 if `as_float` (images: False, kept
    as they are); else ConvertError naming path and key."""
    a = np.asarray(array)
    if a.ndim != ndim:
        raise ConvertError(path, key, f"expected {ndim}-D, got shape {a.shape}")
    if length is not None and len(a) != length:
        raise ConvertError(path, key, f"has {len(a)} frames, expected {length} (a ragged episode)")
    if as_float:
        if a.dtype.kind not in "fiub":
            raise ConvertError(path, key, f"expected numbers, got dtype {a.dtype}")
        a = a.astype(np.float32)
        if not np.isfinite(a).all():
            raise ConvertError(path, key, "contains NaN or inf")
    return a


def rows(path: str | Path, key: str, array: np.ndarray, length: int | None = None) -> np.ndarray:
    """A per-frame array (T,), (T, D) or (T, d1, d2, ...) as finite float32 (T, D) (trailing dims flattened);
    else ConvertError naming path and key."""
    a = np.asarray(array)
    if a.ndim == 0:
        raise ConvertError(path, key, f"expected one row per frame, got a scalar of shape {a.shape}")
    return check_array(path, key, a.reshape(len(a), -1), 2, length)  # (T, D)


def image_layout(path: str | Path, key: str, shape: Sequence[int]) -> tuple[int, int, bool]:
    """(height, width, channel_first) of a camera array of `shape` (T, H, W, 3) or (T, 3, H, W);
    else ConvertError naming path and key."""
    shape = tuple(int(s) for s in shape)
    if len(shape) == 4 and shape[-1] == 3:
        return shape[1], shape[2], False
    if len(shape) == 4 and shape[1] == 3:
        return shape[2], shape[3], True
    raise ConvertError(path, key, f"expected camera frames (T, H, W, 3) or (T, 3, H, W), got shape {shape}")


def camera_frames(path: str | Path, key: str, array: np.ndarray, length: int | None = None) -> np.ndarray:
    """Camera frames as uint8 (T, H, W, 3): channel-first (T, 3, H, W) is transposed and floats in [0, 255]
    are rounded (Diffusion Policy's PushT stores float32 pixels); else ConvertError naming path and key."""
    a = np.asarray(array)
    _, _, channel_first = image_layout(path, key, a.shape)
    if length is not None and len(a) != length:
        raise ConvertError(path, key, f"has {len(a)} frames, expected {length} (a ragged episode)")
    if channel_first:
        a = a.transpose(0, 2, 3, 1)  # (T, 3, H, W) -> (T, H, W, 3)
    if a.dtype == np.uint8:
        return a
    if a.dtype.kind in "iu" or a.dtype.kind == "f":
        if a.size and not (np.isfinite(a).all() and a.min() >= 0 and a.max() <= 255):
            raise ConvertError(path, key, f"{a.dtype} pixels must lie in [0, 255]")
        return np.rint(a).astype(np.uint8)
    raise ConvertError(path, key, f"expected uint8 pixels, got dtype {a.dtype}")


def column_names(parts: Sequence[tuple[str, int]],
                 known: Mapping[str, Sequence[str]] | None = None) -> list[str]:
    """Names of the columns of concatenated parts [(key, dim)]: `known[key]` where it has `dim` names,
    else `<key>_<i>` (or just `key` for a 1-D part)."""
    names: list[str] = []
    for key, dim in parts:
        given = list((known or {}).get(key, ()))
        names += given if len(given) == dim else ([key] if dim == 1 else [f"{key}_{i}" for i in range(dim)])
    return names


def one_line(error: BaseException) -> str:
    """A library's error message on one line (h5py, zarr and numpy messages may span several)."""
    return " ".join(str(error).split())
