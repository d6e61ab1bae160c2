"""The episode-shard format, read side: what training, evaluation and the data tools all read.

One WebDataset sample holds one whole episode (`<key>.meta.json`, `<key>.state.npy` float32 [T, S],
`<key>.action.npy` float32 [T, A], optional extra files such as camera frames); a dataset directory holds
`shard-000000.tar`, ... and `manifest.json` (embodiment spec, shard list, counts, normalization stats,
instructions, provenance). The write side is data_tools/shards.py (`write_dataset`), which imports this.
"""

from __future__ import annotations

import io
import json
import tarfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from dit_policy.data.remote import ShardReadError, is_remote, join, read_bytes

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
SHARD_PATTERN = "shard-{:06d}.tar"
STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")
REQUIRED_MANIFEST_KEYS = (
    "format_version",
    "dataset",
    "embodiment",
    "shards",
    "num_episodes",
    "num_frames",
    "stats",
    "tasks",
    "instructions",
)
REQUIRED_EMBODIMENT_KEYS = ("name", "state_dim", "action_dim")
REQUIRED_META_KEYS = ("dataset", "embodiment", "task", "instruction", "segments", "fps", "length")
GENERATE_HINT = "dit-data generate metaworld --suite mt10 --episodes-per-task 50 --out {path}"


def load_manifest(dataset_dir: str | Path) -> dict:
    """Read and check `<dataset_dir>/manifest.json` (a path to the file itself works too; a URL root is read
    through `dit_policy.data.remote`).

    Raises FileNotFoundError (saying how to generate data) if there is none, and ValueError naming the
    file if it is not valid JSON, lacks required keys, or has an unsupported format version.
    """
    if is_remote(dataset_dir):  # a URL root (dit_policy.data.remote)
        url = str(dataset_dir)
        path = url if url.endswith("/" + MANIFEST_NAME) else join(url, MANIFEST_NAME)
        try:
            raw = read_bytes(path)
        except ShardReadError as e:
            raise FileNotFoundError(f"no dataset at {url}: {e}") from None
    else:
        path = Path(dataset_dir)
        if path.name != MANIFEST_NAME or path.is_dir():
            path = path / MANIFEST_NAME
        if not path.is_file():
            raise FileNotFoundError(
                f"no dataset at {path.parent} ({MANIFEST_NAME} missing); generate one with: "
                + GENERATE_HINT.format(path=path.parent)
            )
        raw = path.read_bytes()
    try:
        manifest = json.loads(raw.decode())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(manifest).__name__}")
    missing = [k for k in REQUIRED_MANIFEST_KEYS if k not in manifest]
    if missing:
        raise ValueError(f"{path} lacks required keys {missing}")
    if manifest["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format_version {manifest['format_version']!r}, this version reads {FORMAT_VERSION}"
        )
    emb = manifest["embodiment"]
    if not isinstance(emb, dict) or any(k not in emb for k in REQUIRED_EMBODIMENT_KEYS):
        raise ValueError(f"{path}: embodiment must hold {list(REQUIRED_EMBODIMENT_KEYS)}")
    shards = manifest["shards"]
    if not isinstance(shards, list) or any(not isinstance(s, dict) or "path" not in s for s in shards):
        raise ValueError(f"{path}: shards must be a list of {{'path': ..., 'episodes': ..., 'frames': ...}}")
    for part, dim in (("state", emb["state_dim"]), ("action", emb["action_dim"])):
        stats = manifest["stats"].get(part) if isinstance(manifest["stats"], dict) else None
        if not isinstance(stats, dict) or any(len(stats.get(k, ())) != dim for k in STAT_KEYS):
            raise ValueError(f"{path}: stats.{part} must hold {list(STAT_KEYS)} with {dim} values each")
    return manifest


def shard_paths(dataset_dir: str | Path, manifest: dict | None = None) -> list[str]:
    """Absolute paths of the shards listed in the dataset's manifest, in manifest order."""
    root = Path(dataset_dir)
    manifest = manifest if manifest is not None else load_manifest(root)
    return [str((root / s["path"]).resolve()) for s in manifest["shards"]]


def split_member_name(name: str) -> tuple[str, str]:
    """WebDataset's split of a tar member name into (sample key, file suffix) at the first dot."""
    head, _, base = name.rpartition("/")
    stem, _, ext = base.partition(".")
    return (f"{head}/{stem}" if head else stem), ext


def iter_tar_samples(
    path: str | Path, suffixes: Sequence[str] | None = None
) -> Iterator[tuple[str, dict[str, bytes]]]:
    """Yield (key, {suffix: bytes}) per sample of a tar shard, grouping consecutive members by key.

    Only files whose suffix is in `suffixes` are read (all if None); a key whose files are not
    contiguous is yielded more than once, which callers report as a duplicate. Tar errors propagate.
    """
    with tarfile.open(path, "r:") as tf:
        key: str | None = None
        files: dict[str, bytes] = {}
        for member in tf:
            if not member.isfile():
                continue
            k, ext = split_member_name(member.name)
            if key is not None and k != key:
                yield key, files
                files = {}
            key = k
            if suffixes is None or ext in suffixes:
                handle = tf.extractfile(member)
                data = handle.read() if handle is not None else b""
                if len(data) != member.size:
                    raise tarfile.ReadError(f"{member.name}: read {len(data)} of {member.size} bytes")
                files[ext] = data
        if key is not None:
            yield key, files


def decode_episode(sample: dict, state_dim: int, action_dim: int) -> dict:
    """Raw tar sample (bytes per extension) -> {"meta", "state" [T,S], "action" [T,A]}; raises on corruption."""
    key = sample.get("__key__", "?")
    for ext in ("meta.json", "state.npy", "action.npy"):
        if ext not in sample:
            raise ValueError(f"sample {key} lacks {ext}")
    meta = json.loads(sample["meta.json"])
    state = np.load(io.BytesIO(sample["state.npy"]), allow_pickle=False).astype(np.float32)
    action = np.load(io.BytesIO(sample["action.npy"]), allow_pickle=False).astype(np.float32)
    if state.ndim != 2 or state.shape[1] != state_dim:
        raise ValueError(f"sample {key}: state shape {state.shape}, expected [T, {state_dim}]")
    if action.ndim != 2 or action.shape[1] != action_dim or len(action) != len(state):
        raise ValueError(f"sample {key}: action shape {action.shape}, expected [{len(state)}, {action_dim}]")
    if not (np.isfinite(state).all() and np.isfinite(action).all()):
        raise ValueError(f"sample {key}: non-finite state/action values")
    if "segments" not in meta:
        meta["segments"] = [{"start": 0, "end": len(state), "instruction": meta.get("instruction", "")}]
    return {"key": key, "meta": meta, "state": state, "action": action}
