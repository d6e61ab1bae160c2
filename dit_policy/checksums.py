"""sha256 manifests of checkpoint dirs: training/checkpoint.py writes them, every reader checks them.

A checkpoint's manifest.json maps each file (relative path) to {"sha256", "bytes"}. A file that is missing,
torn (another size) or flipped (another hash) is a CheckpointError whose one line names the file.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

MANIFEST = "manifest.json"


class CheckpointError(ValueError):
    """A checkpoint that is incomplete, damaged or unwritable; the message is one line naming the file."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verify(ckpt: str | Path, only: Iterable[str] | None = None) -> dict:
    """The manifest of `ckpt` after checking the size and sha256 of every listed file (or of the listed ones
    among `only`); CheckpointError otherwise."""
    ckpt = Path(ckpt)
    try:
        manifest = json.loads((ckpt / MANIFEST).read_text())
        files = manifest["files"]
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {ckpt} has no {MANIFEST} (an incomplete or pre-manifest write)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"checkpoint file {ckpt / MANIFEST} is unreadable: {err}") from None
    wanted = None if only is None else set(only)
    for rel, entry in files.items():
        if wanted is not None and rel not in wanted:
            continue
        path = ckpt / rel
        if not path.is_file():
            raise CheckpointError(f"checkpoint file {path} is missing")
        if path.stat().st_size != entry["bytes"]:
            raise CheckpointError(f"checkpoint file {path} is torn: {path.stat().st_size} bytes, the manifest "
                                  f"says {entry['bytes']}")
        if sha256(path) != entry["sha256"]:
            raise CheckpointError(f"checkpoint file {path} is corrupt: its sha256 differs from the manifest's")
    return manifest
