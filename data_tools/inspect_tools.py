"""Look at a shard dataset: a human summary (`inspect`) and a full integrity check (`validate`).

Camera files (listed in the manifest's `embodiment.cameras`) are decoded in full by `validate`; inspect only
reads the manifest and the meta.json files.
"""

from __future__ import annotations

import io
import json
import tarfile
import zlib
from collections import Counter, defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_tools.shards import REQUIRED_META_KEYS, iter_tar_samples, load_manifest
from dit_policy.data import codecs

CAMERA_KEYS = ("name", "height", "width", "codec", "file")


@dataclass
class ValidationReport:
    """Outcome of `validate_dataset`: problems as (where, reason), and what was read successfully."""

    problems: list[tuple[str, str]] = field(default_factory=list)
    shards: int = 0
    episodes: int = 0
    frames: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def _load_array(data: bytes | None, name: str, dim: int, length: int | None) -> tuple[np.ndarray | None, str]:
    """Decode one .npy file and check it is finite float32 [length, dim]; returns (array, reason)."""
    if data is None:
        return None, f"{name} missing"
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # np.load raises many types on garbage (ValueError, EOFError, ...)
        return None, f"{name} does not load ({type(e).__name__}: {e})"
    if array.dtype != np.float32:
        return None, f"{name} has dtype {array.dtype}, expected float32"
    if array.ndim != 2 or array.shape[1] != dim:
        return None, f"{name} has shape {list(array.shape)}, expected [T, {dim}]"
    if length is not None and array.shape[0] != length:
        return None, f"{name} has {array.shape[0]} frames, meta.json says length {length}"
    if not np.isfinite(array).all():
        return None, f"{name} contains NaN or inf"
    return array, ""


def camera_problems(embodiment: Mapping) -> list[str]:
    """Problems of the manifest's `embodiment.cameras` list (empty if fine or absent)."""
    cams = embodiment.get("cameras", [])
    if not isinstance(cams, list):
        return [f"embodiment.cameras must be a list, got {type(cams).__name__}"]
    problems = []
    for i, cam in enumerate(cams):
        if not isinstance(cam, dict) or any(k not in cam for k in CAMERA_KEYS):
            problems.append(f"embodiment.cameras[{i}] must hold {list(CAMERA_KEYS)}, got {cam!r}")
        elif cam["codec"] not in codecs.CODEC_IDS:
            problems.append(f"embodiment.cameras[{i}] ({cam['name']}) has unknown codec {cam['codec']!r}")
        elif not all(isinstance(cam[k], int) and cam[k] > 0 for k in ("height", "width")):
            problems.append(f"embodiment.cameras[{i}] ({cam['name']}) needs positive integer height/width")
    files = [c.get("file") for c in cams if isinstance(c, dict)]
    if len(set(files)) != len(files):
        problems.append(f"embodiment.cameras list the same file twice: {files}")
    return problems


def _check_camera(data: bytes | None, cam: Mapping, length: int | None) -> str:
    """Decode one camera file and check it is uint8 [length, height, width, 3]; returns the reason or ''."""
    name = cam["file"]
    if data is None:
        return f"{name} missing"
    try:
        frames = codecs.decode_frames(data, cam["codec"])
    except ValueError as e:
        return f"{name} does not decode ({e})"
    want = [length if length is not None else frames.shape[0], cam["height"], cam["width"], 3]
    if frames.dtype != np.uint8 or list(frames.shape) != want:
        return f"{name} holds {frames.dtype} {list(frames.shape)}, expected uint8 {want}"
    return ""


def check_sample(files: Mapping[str, bytes], embodiment: Mapping) -> tuple[list[str], dict | None]:
    """Problems of one sample's files (empty if fine) and its parsed meta.json (None if unreadable).

    Camera files are checked when the embodiment lists cameras (assumed well-formed: see `camera_problems`).
    """
    reasons: list[str] = []
    meta: dict | None = None
    try:
        meta = json.loads(files["meta.json"]) if "meta.json" in files else None
        if meta is None:
            reasons.append("meta.json missing")
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        reasons.append(f"meta.json does not parse ({e})")
    length = None
    if meta is not None:
        if not isinstance(meta, dict):
            reasons.append("meta.json is not a JSON object")
            meta = None
        else:
            missing = [k for k in REQUIRED_META_KEYS if k not in meta]
            if missing:
                reasons.append(f"meta.json lacks {missing}")
            length = meta.get("length") if isinstance(meta.get("length"), int) else None
            if meta.get("embodiment") not in (None, embodiment["name"]):
                reasons.append(
                    f"meta.json embodiment {meta['embodiment']!r} != manifest {embodiment['name']!r}"
                )
    for name, dim in (("state.npy", embodiment["state_dim"]), ("action.npy", embodiment["action_dim"])):
        _, reason = _load_array(files.get(name), name, int(dim), length)
        if reason:
            reasons.append(reason)
    for cam in embodiment.get("cameras", []):
        reason = _check_camera(files.get(cam["file"]), cam, length)
        if reason:
            reasons.append(reason)
    return reasons, meta


def validate_dataset(dataset_dir: str | Path) -> ValidationReport:
    """Read every sample of every shard in the manifest and check it; never raises for bad shard data.

    Checks per sample: meta.json parses and has the required keys; state/action are finite float32
    [T, state_dim] / [T, action_dim] with T = meta length; each camera the manifest lists has its file,
    which decodes to uint8 [T, height, width, 3]. Per dataset: keys are unique, per-shard and total
    episode/frame counts match the manifest, and listed shards exist and are readable tars.
    Raises ValueError if the manifest lists h264 cameras and PyAV is not installed (nothing can be checked).
    """
    root = Path(dataset_dir)
    manifest = load_manifest(root)  # a missing or broken manifest is an error, not a report
    emb = manifest["embodiment"]
    report = ValidationReport()
    bad_cameras = camera_problems(emb)
    if bad_cameras:
        report.problems += [("manifest.json", p) for p in bad_cameras]
        emb = {**emb, "cameras": []}  # still check everything else
    for cam in emb.get("cameras", []):
        codecs.check_encodable(cam["codec"], cam["height"], cam["width"])  # e.g. h264 without PyAV
    seen: dict[str, str] = {}
    for entry in manifest["shards"]:
        name = entry["path"]
        path = root / name
        episodes = frames = 0
        if not path.is_file():
            report.problems.append((name, "shard file missing"))
            continue
        try:
            for key, files in iter_tar_samples(path):
                where = f"{name}: sample {key}"
                if key in seen:
                    report.problems.append((where, f"duplicate key (also in {seen[key]})"))
                seen[key] = name
                reasons, meta = check_sample(files, emb)
                report.problems += [(where, r) for r in reasons]
                episodes += 1
                if not reasons and meta is not None:
                    frames += int(meta["length"])
        except (tarfile.TarError, OSError, EOFError, zlib.error) as e:
            report.problems.append(
                (name, f"unreadable tar after {episodes} samples ({type(e).__name__}: {e})")
            )
        report.shards += 1
        report.episodes += episodes
        report.frames += frames
        for what, got in (("episodes", episodes), ("frames", frames)):
            if what in entry and entry[what] != got:
                report.problems.append((name, f"manifest lists {entry[what]} {what}, read {got}"))
    for what, got in (("num_episodes", report.episodes), ("num_frames", report.frames)):
        if manifest[what] != got:
            report.problems.append(("manifest.json", f"{what} is {manifest[what]}, read {got}"))
    listed = {s["path"] for s in manifest["shards"]}
    for extra in sorted(p.name for p in root.glob("*.tar") if p.name not in listed):
        report.problems.append((extra, "tar file in the directory is not listed in manifest.json"))
    return report


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def _stats_table(title: str, stats: Mapping[str, list[float]], names: list[str]) -> list[str]:
    lines = [f"{title} stats:", f"  {'dim':<24}{'mean':>10}{'std':>10}{'min':>10}{'max':>10}"]
    for i in range(len(stats["mean"])):
        name = names[i] if i < len(names) else str(i)
        row = "".join(f"{stats[k][i]:>10.4f}" for k in ("mean", "std", "min", "max"))
        lines.append(f"  {name:<24}{row}")
    return lines


def inspect_dataset(dataset_dir: str | Path) -> str:
    """A human-readable summary of a dataset: embodiment, per-task counts, lengths, instructions, shards,
    and per-dimension stats. Reads the manifest and each shard's meta.json files (not the arrays)."""
    root = Path(dataset_dir)
    manifest = load_manifest(root)
    emb = manifest["embodiment"]
    episodes: Counter[str] = Counter()
    frames: Counter[str] = Counter()
    lengths: dict[str, list[int]] = defaultdict(list)
    unreadable: list[str] = []
    for entry in manifest["shards"]:
        try:
            for _, files in iter_tar_samples(root / entry["path"], suffixes=("meta.json",)):
                meta = json.loads(files["meta.json"])
                episodes[meta["task"]] += 1
                frames[meta["task"]] += meta["length"]
                lengths[meta["task"]].append(meta["length"])
        except Exception as e:  # inspect is best effort; `validate` gives the full diagnosis
            unreadable.append(f"{entry['path']} ({type(e).__name__}: {e})")
    prov = manifest.get("provenance", {})
    cams = emb.get("cameras", [])
    cam_text = ", ".join(
        f"{c.get('name')} {c.get('height')}x{c.get('width')} {c.get('codec')}" if isinstance(c, dict) else str(c)
        for c in cams
    ) if isinstance(cams, list) else str(cams)
    out = [
        f"dataset     {manifest['dataset']}  ({root})",
        f"embodiment  {emb['name']}: state_dim={emb['state_dim']} action_dim={emb['action_dim']} "
        f"action_space={emb.get('action_space', '?')} fps={emb.get('fps', '?')} cameras=[{cam_text}]",
        f"episodes    {manifest['num_episodes']}   frames {manifest['num_frames']}   shards {len(manifest['shards'])}",
    ]
    if prov and "converter" in prov:  # written by `dit-data convert`
        out.append(
            f"provenance  {prov.get('converter')} format={prov.get('format', '?')} "
            f"source={prov.get('source', '?')} created={prov.get('created', '?')}"
        )
    elif prov:
        out.append(
            f"provenance  {prov.get('generator', '?')} seed={prov.get('seed', '?')} "
            f"created={prov.get('created', '?')} failed_episodes={prov.get('failed_episodes', {})}"
        )
        for task, counts in prov.get("modes", {}).items():  # multimodal experts (wall tasks): routes taken
            out.append(f"modes       {task}: {counts} (normalized entropy {prov['mode_entropy'][task]:.3f})")
    all_lengths = [n for v in lengths.values() for n in v]
    if all_lengths:
        out.append(
            f"length      min {min(all_lengths)}  mean {np.mean(all_lengths):.1f}  max {max(all_lengths)}"
        )
    out += ["", f"  {'task':<28}{'episodes':>9}{'frames':>9}{'len min':>9}{'mean':>8}{'max':>6}"]
    for task in list(manifest["tasks"]) + sorted(set(episodes) - set(manifest["tasks"])):
        ls = lengths.get(task, [])
        span = f"{min(ls):>9}{np.mean(ls):>8.1f}{max(ls):>6}" if ls else f"{'-':>9}{'-':>8}{'-':>6}"
        out.append(f"  {task:<28}{episodes[task]:>9}{frames[task]:>9}{span}")
    out += ["", "instructions (train | held-out):"]
    for task, sets in manifest["instructions"].items():
        out.append(f"  {task}: {' / '.join(sets.get('train', []))} | {' / '.join(sets.get('heldout', []))}")
    out += ["", "shards:"]
    for entry in manifest["shards"]:
        path = root / entry["path"]
        size = _human_bytes(path.stat().st_size) if path.is_file() else "MISSING"
        out.append(
            f"  {entry['path']:<24}{entry.get('episodes', '?'):>6} ep{entry.get('frames', '?'):>8} frames"
            f"{size:>12}"
        )
    for bad in unreadable:
        out.append(f"  unreadable: {bad} (run `dit-data validate {root}`)")
    out.append("")
    out += _stats_table("state", manifest["stats"]["state"], list(emb.get("state_names", [])))
    out += _stats_table("action", manifest["stats"]["action"], list(emb.get("action_names", [])))
    return "\n".join(out)
