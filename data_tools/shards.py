"""Episode shards: the on-disk format every generator and converter writes, and its manifest.

One WebDataset sample holds one whole episode:

    <key>.meta.json    dataset, embodiment, task, instruction, segments, fps, length, ...
    <key>.state.npy    float32 [T, state_dim]
    <key>.action.npy   float32 [T, action_dim]
    <key>.<extra>      optional extra files (e.g. compressed camera frames), stored verbatim

`write_dataset` streams episodes into `shard-000000.tar`, ... inside a temporary directory next to
the target, writes `manifest.json` (embodiment spec, shard list, counts, normalization stats,
instructions, provenance) and only then renames the directory into place, so an interrupted run never
leaves a dataset that looks complete. Tar headers carry a fixed mtime (`SOURCE_DATE_EPOCH`, default 0),
so the same episodes always give byte-identical shards.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dit_policy.data.shard_format import (  # noqa: F401 - the read side, re-exported for the data tools
    FORMAT_VERSION,
    GENERATE_HINT,
    MANIFEST_NAME,
    REQUIRED_EMBODIMENT_KEYS,
    REQUIRED_MANIFEST_KEYS,
    REQUIRED_META_KEYS,
    SHARD_PATTERN,
    STAT_KEYS,
    iter_tar_samples,
    load_manifest,
    shard_paths,
    split_member_name,
)


@dataclass
class Episode:
    """One episode ready to be written as one WebDataset sample.

    Args:
        key: unique sample key; no '.' or '/' (WebDataset splits file names at the first dot).
        meta: JSON-serializable metadata; must hold `REQUIRED_META_KEYS` (`length` is filled in if absent).
        state: [T, state_dim] observations; state[t] is observed before action[t] is taken.
        action: [T, action_dim] actions actually executed.
        extras: extra files of the sample, name -> bytes (e.g. {"cam_front.mp4": b"..."}).
    """

    key: str
    meta: dict
    state: np.ndarray
    action: np.ndarray
    extras: dict[str, bytes] = field(default_factory=dict)


def compute_stats(arrays: list[np.ndarray]) -> dict[str, list[float]]:
    """Per-dimension mean/std/min/max/q01/q99 over all rows of `arrays` (each [T, D]), in float64.

    `std` is the population standard deviation (ddof=0). Values are plain Python floats, ready for JSON.
    """
    if not arrays:
        raise ValueError("compute_stats needs at least one array")
    dims = {a.shape[-1] if a.ndim == 2 else None for a in arrays}
    if len(dims) != 1 or None in dims:
        raise ValueError(
            f"compute_stats needs 2-D arrays with one shared last dim, got shapes "
            f"{sorted({a.shape for a in arrays})[:4]}"
        )
    x = np.concatenate([np.asarray(a, dtype=np.float64) for a in arrays], axis=0)  # (N, D)
    if x.shape[0] == 0:
        raise ValueError("compute_stats got zero rows")
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    values = {
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "q01": q01,
        "q99": q99,
    }
    return {k: [float(v) for v in values[k]] for k in STAT_KEYS}


def check_camera_options(cameras: Sequence[str], known: Sequence[str], image_size: int, codec: str,
                         label: str) -> None:
    """The camera arguments of a simulator generator: distinct cameras of `known`, a sane size, an encodable
    codec; else one ValueError line. Sets MUJOCO_GL=egl (headless, inherited by the workers) unless set."""
    from dit_policy.data import codecs

    unknown = [c for c in cameras if c not in known]
    if unknown or len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras must be distinct {label} cameras {list(known)}, got {list(cameras)}")
    if not 8 <= image_size <= 1024:
        raise ValueError(f"image_size must be in [8, 1024] pixels, got {image_size}")
    codecs.check_encodable(codec, image_size, image_size)
    os.environ.setdefault("MUJOCO_GL", "egl")


def camera_entries(cameras: Sequence[str], image_size: int, codec: str) -> list[dict]:
    """The manifest's `embodiment.cameras` of rendered square frames: [{name, height, width, codec, file}]."""
    from dit_policy.data import codecs

    return [{"name": c, "height": image_size, "width": image_size, "codec": codec,
             "file": codecs.file_name(c, codec)} for c in cameras]


def render_provenance(renderer: str, rotated_180: list[str], codec: str) -> dict:
    """The provenance entry `render` of a generator that renders cameras."""
    from dit_policy.data import codecs

    return {"renderer": renderer, "mujoco_gl": os.environ["MUJOCO_GL"], "rotated_180": rotated_180,
            "codec_opts": codecs.DEFAULT_OPTS[codec]}


def check_output_dir(out_dir: str | Path, overwrite: bool) -> Path:
    """Refuse to write into an existing non-empty directory (or a file) unless `overwrite`."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output path {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"output directory {out} is not empty; pass --overwrite to replace it")
    return out


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _encode(ep: Episode, embodiment: Mapping) -> tuple[dict[str, bytes], np.ndarray, np.ndarray]:
    """Check one episode against the embodiment and encode its files. Raises ValueError naming the key."""
    if not ep.key or "." in ep.key or "/" in ep.key:
        raise ValueError(f"episode key {ep.key!r} must be non-empty and contain no '.' or '/'")
    state = np.asarray(ep.state, dtype=np.float32)
    action = np.asarray(ep.action, dtype=np.float32)
    s_dim, a_dim = int(embodiment["state_dim"]), int(embodiment["action_dim"])
    if state.ndim != 2 or state.shape[1] != s_dim:
        raise ValueError(f"episode {ep.key}: state shape {state.shape}, expected [T, {s_dim}]")
    if action.ndim != 2 or action.shape[1] != a_dim:
        raise ValueError(f"episode {ep.key}: action shape {action.shape}, expected [T, {a_dim}]")
    if len(state) != len(action) or len(state) == 0:
        raise ValueError(f"episode {ep.key}: state has {len(state)} frames, action {len(action)}")
    if not (np.isfinite(state).all() and np.isfinite(action).all()):
        raise ValueError(f"episode {ep.key}: state/action contain NaN or inf")
    meta = dict(ep.meta)
    meta.setdefault("length", len(state))
    missing = [k for k in REQUIRED_META_KEYS if k not in meta]
    if missing:
        raise ValueError(f"episode {ep.key}: meta lacks {missing}")
    if meta["length"] != len(state):
        raise ValueError(f"episode {ep.key}: meta length {meta['length']} != {len(state)} frames")
    files = {
        "meta.json": json.dumps(meta, sort_keys=True).encode(),
        "state.npy": _npy_bytes(state),
        "action.npy": _npy_bytes(action),
    }
    for name, data in ep.extras.items():
        if name in files:
            raise ValueError(f"episode {ep.key}: extra file {name!r} clashes with a standard file")
        files[name] = bytes(data)
    return files, state, action


def _install(tmp: Path, out: Path, overwrite: bool) -> None:
    """Move the finished `tmp` directory to `out`, replacing `out` only if allowed."""
    check_output_dir(out, overwrite)  # again: something may have appeared while we were writing
    if out.exists():
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old)
    else:
        os.rename(tmp, out)


def write_dataset(
    out_dir: str | Path,
    episodes: Iterable[Episode],
    *,
    embodiment: Mapping,
    dataset_name: str,
    tasks: Sequence[str],
    instructions: Mapping[str, Mapping[str, Sequence[str]]],
    provenance: Mapping,
    episodes_per_shard: int = 100,
    overwrite: bool = False,
) -> dict:
    """Write `episodes` as WebDataset shards plus `manifest.json` into `out_dir`; return the manifest.

    The directory appears only once complete (written to `<out_dir>.tmp-<pid>` and renamed). `provenance`
    is serialized after `episodes` is exhausted, so a generator may fill it in (e.g. failure counts).
    """
    import webdataset as wds  # imported here: it pulls in torch, which inspect/validate do not need

    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    missing = [k for k in REQUIRED_EMBODIMENT_KEYS if k not in embodiment]
    if missing:
        raise ValueError(f"embodiment spec lacks {missing}")
    out = check_output_dir(out_dir, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    mtime = float(os.environ.get("SOURCE_DATE_EPOCH", 0))
    shards: list[dict] = []
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    keys: set[str] = set()
    writer = None
    try:
        for ep in episodes:
            if ep.key in keys:
                raise ValueError(f"duplicate episode key {ep.key!r}")
            keys.add(ep.key)
            files, state, action = _encode(ep, embodiment)
            if writer is None or shards[-1]["episodes"] >= episodes_per_shard:
                if writer is not None:
                    writer.close()
                name = SHARD_PATTERN.format(len(shards))
                writer = wds.TarWriter(str(tmp / name), encoder=False, mtime=mtime, format="PAX_FORMAT")
                shards.append({"path": name, "episodes": 0, "frames": 0})
            writer.write({"__key__": ep.key, **files})
            shards[-1]["episodes"] += 1
            shards[-1]["frames"] += len(state)
            states.append(state)
            actions.append(action)
        if writer is not None:
            writer.close()
            writer = None
        if not shards:
            raise ValueError("no episodes to write")
        manifest = {
            "format_version": FORMAT_VERSION,
            "dataset": dataset_name,
            "embodiment": dict(embodiment),
            "shards": shards,
            "num_episodes": sum(s["episodes"] for s in shards),
            "num_frames": sum(s["frames"] for s in shards),
            "stats": {"state": compute_stats(states), "action": compute_stats(actions)},
            "tasks": list(tasks),
            "instructions": {t: {k: list(v) for k, v in instructions[t].items()} for t in tasks},
            "provenance": dict(provenance),
        }
        (tmp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
        _install(tmp, out, overwrite)
    except BaseException:
        if writer is not None:
            writer.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def read_dataset(dataset_dir: str | Path) -> tuple[dict, dict[str, dict]]:
    """The manifest and every episode of a dataset, decoded, for checks and small datasets:
    {key: {"meta", "state" [T, S], "action" [T, A], "frames": {camera: uint8 [T, H, W, 3]}}}."""
    from dit_policy.data.codecs import decode_frames

    manifest = load_manifest(dataset_dir)
    cameras = manifest["embodiment"].get("cameras", [])
    episodes = {}
    for path in shard_paths(dataset_dir, manifest):
        for key, files in iter_tar_samples(path):
            episodes[key] = {
                "meta": json.loads(files["meta.json"]),
                "state": np.load(io.BytesIO(files["state.npy"]), allow_pickle=False),
                "action": np.load(io.BytesIO(files["action.npy"]), allow_pickle=False),
                "frames": {c["name"]: decode_frames(files[c["file"]], c.get("codec")) for c in cameras},
            }
    return manifest, episodes


def _ignore_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and stops the pool


def worker_pool(workers: int, preload: Sequence[str]):
    """A process pool for the generators: forkserver (modules in `preload` imported once, before the fork)
    where the platform has it, else spawn; workers ignore Ctrl-C so the main process can stop the pool."""
    import multiprocessing as mp

    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(list(preload))
    return ctx.Pool(workers, initializer=_ignore_sigint)
