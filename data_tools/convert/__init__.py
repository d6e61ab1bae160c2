"""`dit-data convert`: external robot datasets -> episode shards (`data_tools.shards`).

    convert("lerobot", "path/to/lerobot_ds", "data/my_ds", ConvertOptions(codec="png"))

Formats (one module each, imported only when asked for, so a missing optional reader never breaks the rest):

    lerobot   LeRobot v3.0 (parquet + concatenated mp4s)       data_tools.convert.lerobot
    hdf5      LIBERO / robomimic-style HDF5                    data_tools.convert.hdf5
    zarr      diffusion_policy zarr replay buffers             data_tools.convert.zarr_replay
    calvin    CALVIN episode npz files + language annotations  data_tools.convert.calvin
    rlds      RLDS / Open X-Embodiment TFRecord episodes       data_tools.convert.rlds

Every module defines `NAME`, `DEFAULT_KEYS` and `open_source(src, opts) -> Source` (see `common`).
`convert` opens and checks the source before anything is written, then streams its episodes through
`shards.write_dataset`, which builds the dataset in a temporary directory and renames it into place: a
source that turns out malformed half-way leaves nothing at `out`, and an existing dataset there survives.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Iterator
from datetime import datetime, timezone
from itertools import islice
from pathlib import Path
from types import ModuleType

from tqdm import tqdm

import dit_policy
from data_tools.convert.common import ConvertError, ConvertOptions, Source
from data_tools.shards import Episode, check_output_dir, write_dataset
from dit_policy.data import codecs
from dit_policy.registry import Registry

CONVERTERS = Registry("format")  # format name -> its converter module's dotted path, imported on first use
CONVERTERS.register("lerobot", "data_tools.convert.lerobot")
CONVERTERS.register("hdf5", "data_tools.convert.hdf5")
CONVERTERS.register("zarr", "data_tools.convert.zarr_replay")
CONVERTERS.register("calvin", "data_tools.convert.calvin")
CONVERTERS.register("rlds", "data_tools.convert.rlds")
FORMATS = tuple(CONVERTERS.names())

__all__ = ["CONVERTERS", "FORMATS", "ConvertError", "ConvertOptions", "Source", "convert", "converter"]


def converter(fmt: str) -> ModuleType:
    """The converter module of `fmt`, imported on first use; ValueError for an unknown or unloadable one."""
    module = CONVERTERS.get(fmt)  # ValueError naming the known formats
    try:
        return importlib.import_module(module)
    except ImportError as e:  # the module itself, or a reader it needs (h5py, zarr, ...), is missing
        raise ValueError(f"the {fmt} converter cannot be loaded ({type(e).__name__}: {e})") from None


def _check_paths(src: Path, out: Path) -> None:
    if not src.exists():
        raise ConvertError(src, None, "source dataset does not exist")
    s, o = src.resolve(), out.resolve()
    if o == s or o in s.parents:
        raise ValueError(f"--out {out} would replace the source dataset {src}; choose another directory")


def _timed(episodes: Iterator[Episode], provenance: dict) -> Iterator[Episode]:
    """Pass `episodes` through; once exhausted, add the conversion speed to `provenance` (`write_dataset`
    serializes provenance only after the episodes run out)."""
    start = time.perf_counter()
    n = frames = 0
    for ep in episodes:
        n += 1
        frames += len(ep.state)
        yield ep
    seconds = max(time.perf_counter() - start, 1e-9)
    provenance.update(convert_seconds=round(seconds, 3), episodes_per_second=round(n / seconds, 2),
                      frames_per_second=round(frames / seconds, 1))


def convert(
    fmt: str,
    src: str | Path,
    out: str | Path,
    opts: ConvertOptions | None = None,
    *,
    overwrite: bool = False,
    progress: bool = True,
    episodes_per_shard: int = 100,
) -> dict:
    """Convert the `fmt` dataset at `src` into episode shards at `out`; return the manifest written.

    The source is opened and checked first (layout, keys, version, lengths), so most problems fail before
    a shard is written. Conversion speed lands in the manifest's provenance (`episodes_per_second`).
    Raises ConvertError (a ValueError) naming the file and key for a malformed source, ValueError for bad
    options and FileExistsError if `out` is non-empty and not `overwrite`.
    """
    opts = opts or ConvertOptions()
    module = converter(fmt)
    src, out = Path(src), Path(out)
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    if opts.limit < 0:
        raise ValueError(f"limit must be >= 0 (0 = all), got {opts.limit}")
    if opts.fps is not None and not opts.fps > 0:
        raise ValueError(f"fps must be > 0, got {opts.fps}")
    if opts.codec not in codecs.CODEC_IDS:
        raise ValueError(f"unknown frame codec {opts.codec!r}, expected one of {sorted(codecs.CODEC_IDS)}")
    keys = opts.key_map(module.DEFAULT_KEYS)
    _check_paths(src, out)
    check_output_dir(out, overwrite)  # fail before reading a possibly large source
    source: Source = module.open_source(src, opts)
    merged = {
        "converter": module.__name__,
        "format": module.NAME,
        "source": str(src.resolve()),
        "key_map": keys,
        "dit_policy_version": dit_policy.__version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": list(sys.argv),
        **source.provenance,  # a converter may refine key_map (e.g. the cameras it resolved)
    }
    provenance = source.provenance  # the same dict, so a source may still fill it in while it streams
    provenance.clear()
    provenance.update(merged)
    if source.embodiment.get("cameras"):
        provenance["codec_opts"] = codecs.DEFAULT_OPTS[opts.codec]
    total = min(source.num_episodes, opts.limit) if opts.limit else source.num_episodes
    episodes = source.episodes()
    if opts.limit:
        episodes = islice(episodes, opts.limit)
    with tqdm(_timed(episodes, provenance), total=total, unit="ep", desc=f"convert {fmt}",
              disable=not progress, dynamic_ncols=True) as bar:
        return write_dataset(
            out,
            bar,
            embodiment=source.embodiment,
            dataset_name=source.dataset,
            tasks=source.tasks,
            instructions=source.instructions,
            provenance=provenance,
            episodes_per_shard=episodes_per_shard,
            overwrite=overwrite,
        )
