"""robomimic / LIBERO HDF5 demonstrations -> episode shards.

The layout (robomimic's `demo.hdf5`, which LIBERO, MimicGen and robosuite's converters share):

    data                    group; attrs: `env_args` (JSON: env_name, env_kwargs), LIBERO also `problem_info`
                            (JSON with `language_instruction`), `bddl_file_name`, `macros_image_convention`
      demo_K                one group per demonstration, converted in numeric order of K
        actions             (T, A) the executed actions
        obs/<key>           (T, ...) per-frame observations: low-dim state or camera frames (T, H, W, 3) uint8

`src` is one `.hdf5`/`.h5` file or a directory searched recursively for them (LIBERO ships one file per task,
e.g. `KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5`).

Key roles (`--key ROLE=KEY`); state and camera keys are looked up under `obs/` first, then in the demo group
(so `state=states` reads the raw MuJoCo states):

    state       comma-separated keys, concatenated in order (trailing dims flattened)
                robomimic: robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos;
                LIBERO: ee_pos,ee_ori,gripper_states
    action      actions
    cameras     comma-separated keys; by default those of robomimic's agentview_image,robot0_eye_in_hand_image
                (LIBERO: agentview_rgb,eye_in_hand_rgb) that the first demo has; named ones must exist
    instruction the `data` attribute holding the instruction (default problem_info: JSON with
                `language_instruction`, or plain text)
    flavor      auto (LIBERO when `data` has `problem_info` or the first demo has `obs/ee_pos`), robomimic or
                libero: picks the defaults above, the embodiment name and nothing else
    flip        cameras whose rows are reversed (vertical flip), e.g. to undo the OpenGL bottom-up row order
                of robosuite/LIBERO renders (LIBERO's raw images are stored upside down)
    rotate180   cameras rotated by 180 degrees (rows and columns reversed), the fix OpenVLA-style LIBERO
                pipelines apply

Nothing is flipped by default for robomimic files: the frames are stored as the file holds them and the file's
`macros_image_convention` attribute, if any, is recorded in the provenance.

LIBERO files (flavor libero) with LIBERO's state keys and 7-D actions and no `--embodiment` get the embodiment
spec of the LIBERO env (`dit_policy.envs.libero_env.EMBODIMENT`, "panda_libero": ee pos, ee axis-angle,
gripper qpos; OSC_POSE deltas; 20 fps), the one `dit-data generate libero` writes and the libero-object
suite evaluates, so a policy trained on converted LIBERO data runs on the suite with no edits. Their cameras
take the env's names (agentview_rgb -> agentview, eye_in_hand_rgb -> robot0_eye_in_hand) and, unless the file
says `macros_image_convention` "opencv" or `flip`/`rotate180` is given, are flipped upright (`libero_env.RAW_FIX`:
LIBERO stores OpenGL's bottom-up rows), as the env renders them.

The instruction of a file's episodes is `opts.instruction`, else the instruction attribute, else (for files
named like LIBERO's `..._demo.hdf5`) the file name without `_demo` and the leading upper-case scene words,
underscores read as spaces, else the task name. The task is the file name without `_demo` for LIBERO-named
files, else `env_args.env_name`, else the file stem. fps: `opts.fps`, else 20 (robomimic's and LIBERO's
control rate).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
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

NAME = "hdf5"
DEFAULT_KEYS: dict[str, str] = {
    "state": "robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos",
    "action": "actions",
    "cameras": "agentview_image,robot0_eye_in_hand_image",
    "instruction": "problem_info",
    "flavor": "auto",
    "flip": "",
    "rotate180": "",
}
LIBERO_KEYS: dict[str, str] = {
    **DEFAULT_KEYS,
    "state": "ee_pos,ee_ori,gripper_states",
    "cameras": "agentview_rgb,eye_in_hand_rgb",
}
FLAVORS = ("auto", "robomimic", "libero")
DEFAULT_FPS = {"robomimic": 20.0, "libero": 20.0}
STATE_NAMES = {
    "robot0_eef_pos": ["eef_x", "eef_y", "eef_z"],
    "robot0_eef_quat": ["eef_qx", "eef_qy", "eef_qz", "eef_qw"],  # robosuite's (x, y, z, w) order
    "ee_pos": ["ee_x", "ee_y", "ee_z"],
}
OSC_ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "delta_rx", "delta_ry", "delta_rz", "gripper"]
LIBERO_CAMERA_NAMES = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"}
_DEMO = re.compile(r"demo_(\d+)")
_SUFFIXES = (".hdf5", ".h5")


@dataclass
class _Demo:
    """One checked demonstration, read when its episode is written."""

    file: Path
    rel: str  # the file's path relative to src, without suffix
    name: str  # demo_K
    length: int
    task: str
    instruction: str
    state_paths: list[str]  # dataset paths inside the demo group, in state order
    camera_paths: list[str]


def _files(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise ConvertError(src, None, "does not exist")
    files = sorted(p for p in src.rglob("*") if p.suffix.lower() in _SUFFIXES and p.is_file())
    if not files:
        raise ConvertError(src, None, "holds no .hdf5 or .h5 files")
    return files


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _json_attr(attrs, name: str):
    """A JSON attribute parsed (the raw text if it is not JSON), or None if absent."""
    if name not in attrs:
        return None
    text = _text(attrs[name])
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _lookup(group, key: str, obs_first: bool = True) -> str | None:
    """The path of dataset `key` in a demo group: obs/<key> first, then <key> (the other way round for
    actions)."""
    import h5py

    for path in (f"obs/{key}", key) if obs_first else (key, f"obs/{key}"):
        if path in group and isinstance(group[path], h5py.Dataset):
            return path
    return None


def name_instruction(stem: str) -> str | None:
    """LIBERO's instruction from a file name: 'KITCHEN_SCENE3_turn_on_the_stove_demo' -> 'turn on the stove';
    None unless the name ends in `_demo`."""
    if not stem.endswith("_demo"):
        return None
    words = stem[: -len("_demo")].split("_")
    while words and words[0].isupper():  # the scene prefix: KITCHEN_SCENE3, LIVING_ROOM_SCENE2, ...
        words.pop(0)
    return " ".join(w for w in words if w) or None


def _instruction(value) -> str | None:
    """The instruction of an attribute value: a JSON object's `language_instruction` (a string or a list of
    words), or the text itself."""
    if isinstance(value, dict):
        value = value.get("language_instruction")
    if isinstance(value, list):
        value = " ".join(str(v) for v in value)
    if value is None:
        return None
    text = str(value).strip().strip('"').strip()
    return text or None


def _demo_names(path: Path, data) -> list[str]:
    names = [k for k in data.keys() if _DEMO.fullmatch(k)]
    if not names:
        raise ConvertError(path, "data", "holds no demo_K groups")
    return sorted(names, key=lambda k: int(k[len("demo_"):]))


def _flavor(path: Path, handle, wanted: str) -> str:
    if wanted not in FLAVORS:
        raise ValueError(f"--key flavor={wanted!r}: expected one of {list(FLAVORS)}")
    if wanted != "auto":
        return wanted
    data = handle["data"]
    if "problem_info" in data.attrs:
        return "libero"
    first = data[_demo_names(path, data)[0]]
    return "libero" if "obs/ee_pos" in first and "obs/robot0_eef_pos" not in first else "robomimic"


def _action_space(env_args) -> str:
    ctrl = env_args.get("env_kwargs", {}).get("controller_configs", {}) if isinstance(env_args, dict) else {}
    kind = ctrl.get("type") if isinstance(ctrl, dict) else None
    return str(kind).lower() if kind else "unknown"


def open_source(src: Path, opts: ConvertOptions) -> Source:
    """Check every demo's datasets (by their shapes, nothing is read yet) and return the lazy source."""
    import h5py

    src = Path(src)
    files = _files(src)
    try:
        with h5py.File(files[0], "r") as handle:
            if "data" not in handle:
                raise ConvertError(files[0], "data", "missing (not a robomimic/LIBERO file)")
            flavor = _flavor(files[0], handle, opts.keys.get("flavor", "auto"))
    except OSError as e:
        raise ConvertError(files[0], None, f"cannot be read as HDF5 ({one_line(e)})") from None
    keys = opts.key_map(LIBERO_KEYS if flavor == "libero" else DEFAULT_KEYS)
    state_keys = camera_list(keys["state"])
    if not state_keys:
        raise ValueError("--key state= needs at least one observation key")
    cameras = list(dict.fromkeys(camera_list(keys["cameras"])))  # each camera once
    cameras_named = "cameras" in opts.keys
    flips = {"flip": camera_list(keys["flip"]), "rotate180": camera_list(keys["rotate180"])}
    libero_spec = flavor == "libero" and keys["state"] == LIBERO_KEYS["state"] and not opts.embodiment

    demos: list[_Demo] = []
    dims: dict[str, int] = {}
    sizes: dict[str, tuple[int, int]] = {}
    files_info: dict[str, dict] = {}
    action_space = "unknown"
    for path in files:
        if opts.limit and len(demos) >= opts.limit:
            break
        rel = str(path.relative_to(src).with_suffix("")) if path != src else path.stem
        try:
            handle = h5py.File(path, "r")
        except OSError as e:
            raise ConvertError(path, None, f"cannot be read as HDF5 ({one_line(e)})") from None
        with handle:
            if "data" not in handle:
                raise ConvertError(path, "data", "missing (not a robomimic/LIBERO file)")
            data = handle["data"]
            env_args = _json_attr(data.attrs, "env_args")
            stem = path.stem
            by_name = name_instruction(stem)
            env_name = env_args.get("env_name") if isinstance(env_args, dict) else None
            task = stem[: -len("_demo")] if by_name else str(env_name or stem)
            instruction = (opts.instruction or _instruction(_json_attr(data.attrs, keys["instruction"]))
                           or by_name or task.replace("_", " "))
            if action_space == "unknown":
                action_space = _action_space(env_args)
            names = _demo_names(path, data)
            if not demos and not cameras_named:  # default cameras: the ones the first demo has
                cameras = [c for c in cameras if _lookup(data[names[0]], c)]
            unknown = sorted(set(flips["flip"] + flips["rotate180"]) - set(cameras))
            if unknown:
                raise ValueError(f"--key flip/rotate180 name {unknown}, not among the cameras {cameras}")
            for name in names:
                if opts.limit and len(demos) >= opts.limit:
                    break
                demos.append(_check_demo(path, rel, data[name], name, keys["action"], state_keys, cameras,
                                         dims, sizes, task, instruction))
            files_info[rel] = {
                "demos": len(names),
                "env_args": env_args,
                **{k: _json_attr(data.attrs, k) for k in ("problem_info", "bddl_file_name",
                                                         "macros_image_convention") if k in data.attrs},
            }
    for cam, (h, w) in sizes.items():
        try:
            codecs.check_encodable(opts.codec, h, w)
        except ValueError as e:
            raise ValueError(f"camera {cam}: {e}") from None

    state_parts = [(k, dims[k]) for k in state_keys]
    action_dim = dims["__action__"]
    libero_spec = libero_spec and action_dim == 7
    rename = {c: LIBERO_CAMERA_NAMES.get(c, c) for c in cameras} if libero_spec else {c: c for c in cameras}
    if libero_spec and "flip" not in opts.keys and "rotate180" not in opts.keys:
        conventions = {_text(v.get("macros_image_convention")) for v in files_info.values()}
        if conventions != {"opencv"}:
            flips["flip"] = list(cameras)  # LIBERO's frames are OpenGL's bottom-up rows: upright them
    fps = float(opts.fps or DEFAULT_FPS[flavor])
    embodiment = {
        "name": opts.embodiment or flavor,
        "state_dim": sum(d for _, d in state_parts),
        "action_dim": action_dim,
        "state_names": column_names(state_parts, STATE_NAMES),
        "action_names": (OSC_ACTION_NAMES if action_space == "osc_pose" and action_dim == 7
                         else column_names([(keys["action"], action_dim)])),
        "fps": fps,
        "action_space": action_space,
        "cameras": [camera_spec(rename[c], np.empty((0, *sizes[c], 3), np.uint8), opts.codec) for c in cameras],
    }
    if libero_spec:
        from dit_policy.envs.libero_env import EMBODIMENT as LIBERO_EMBODIMENT

        embodiment.update({k: LIBERO_EMBODIMENT[k] for k in ("name", "state_names", "action_names", "action_space")})
        embodiment["fps"] = float(opts.fps or LIBERO_EMBODIMENT["fps"])
    dataset = src.name if src.is_dir() else demos[0].task
    tasks: list[str] = []
    instructions: dict[str, dict[str, list[str]]] = {}
    for d in demos:
        if d.task not in instructions:
            tasks.append(d.task)
            instructions[d.task] = {"train": []}
        if d.instruction not in instructions[d.task]["train"]:
            instructions[d.task]["train"].append(d.instruction)
    provenance = {
        "flavor": flavor,
        "h5py_version": h5py.__version__,
        "key_map": {**keys, "cameras": ",".join(cameras)},
        "files": files_info,
        "image_fixes": {k: v for k, v in flips.items() if v},
        "camera_names": {c: n for c, n in rename.items() if c != n},
    }

    def episodes() -> Iterator[Episode]:
        handle, opened = None, None
        try:
            for d in demos:
                if d.file != opened:
                    if handle is not None:
                        handle.close()
                    handle, opened = h5py.File(d.file, "r"), d.file
                yield _episode(d, handle["data"][d.name], keys["action"], flips, dataset, embodiment, opts,
                               cameras)
        finally:
            if handle is not None:
                handle.close()

    return Source(dataset=dataset, embodiment=embodiment, num_episodes=len(demos), episodes=episodes,
                  tasks=tasks, instructions=instructions, provenance=provenance)


def _check_demo(path: Path, rel: str, group, name: str, action_key: str, state_keys: list[str],
                cameras: list[str], dims: dict[str, int], sizes: dict[str, tuple[int, int]], task: str,
                instruction: str) -> _Demo:
    """Check one demo's datasets by shape against each other and the demos before (`dims`, `sizes`)."""
    where = f"data/{name}"
    apath = _lookup(group, action_key, obs_first=False)
    if apath is None:
        raise ConvertError(path, f"{where}/{action_key}", "missing")
    shape = group[apath].shape
    if len(shape) != 2 or shape[0] == 0:
        raise ConvertError(path, f"{where}/{apath}", f"expected actions (T, A) with T > 0, got shape {shape}")
    length = shape[0]
    _same(path, f"{where}/{apath}", dims, "__action__", shape[1], "action dim")
    state_paths = []
    for key in state_keys:
        spath = _lookup(group, key)
        if spath is None:
            raise ConvertError(path, f"{where}/obs/{key}", "missing")
        shape = group[spath].shape
        if len(shape) < 1 or shape[0] != length:
            raise ConvertError(path, f"{where}/{spath}",
                               f"has {shape[0] if shape else 0} frames, actions {length} (a ragged episode)")
        _same(path, f"{where}/{spath}", dims, key, int(np.prod(shape[1:], dtype=np.int64)), "dim")
        state_paths.append(spath)
    camera_paths = []
    for cam in cameras:
        cpath = _lookup(group, cam)
        if cpath is None:
            raise ConvertError(path, f"{where}/obs/{cam}", "missing")
        shape = group[cpath].shape
        h, w, _ = image_layout(path, f"{where}/{cpath}", shape)
        if shape[0] != length:
            raise ConvertError(path, f"{where}/{cpath}",
                               f"has {shape[0]} frames, actions {length} (a ragged episode)")
        if sizes.setdefault(cam, (h, w)) != (h, w):
            raise ConvertError(path, f"{where}/{cpath}", f"frames are {h}x{w}, earlier demos {sizes[cam][0]}x"
                               f"{sizes[cam][1]}")
        camera_paths.append(cpath)
    return _Demo(path, rel, name, length, task, instruction, state_paths, camera_paths)


def _same(path: Path, key: str, seen: dict[str, int], slot: str, value: int, what: str) -> None:
    if seen.setdefault(slot, value) != value:
        raise ConvertError(path, key, f"{what} {value}, earlier demos {seen[slot]}")


def _key(rel: str, demo: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", rel) + f"__{demo}"


def _episode(d: _Demo, group, action_key: str, flips: dict[str, list[str]], dataset: str, embodiment: dict,
             opts: ConvertOptions, sources: list[str]) -> Episode:
    where = f"data/{d.name}"
    apath = _lookup(group, action_key, obs_first=False)
    action = rows(d.file, f"{where}/{apath}", group[apath][()], d.length)  # (T, A)
    state = np.concatenate([rows(d.file, f"{where}/{p}", group[p][()], d.length) for p in d.state_paths],
                           axis=1)  # (T, S)
    frames = {}
    for src, cam, cpath in zip(sources, [c["name"] for c in embodiment["cameras"]], d.camera_paths):
        f = camera_frames(d.file, f"{where}/{cpath}", group[cpath][()], d.length)  # (T, H, W, 3)
        if src in flips["flip"]:
            f = f[:, ::-1]
        if src in flips["rotate180"]:
            f = f[:, ::-1, ::-1]
        frames[cam] = f
    segments = [{"start": 0, "end": d.length, "instruction": d.instruction}]
    meta = segment_meta(dataset, embodiment["name"], d.task, segments, embodiment["fps"], d.length,
                        source_file=d.rel, demo=d.name)
    return Episode(key=_key(d.rel, d.name), meta=meta, state=state, action=action,
                   extras=encode_cameras(frames, opts.codec))
