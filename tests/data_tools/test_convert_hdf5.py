"""`convert hdf5`: robomimic / LIBERO HDF5 files, built here with h5py in the published layout, round-trip
losslessly (png) into shards: every state/action value, instruction and frame is checked."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from data_tools.convert import ConvertError, ConvertOptions, convert
from data_tools.convert.hdf5 import name_instruction
from data_tools.shards import read_dataset as read_back

h5py = pytest.importorskip("h5py")

ROBOMIMIC_STATE = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
ROBOMIMIC_DIMS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
LIBERO_DIMS = {"ee_pos": 3, "ee_ori": 3, "gripper_states": 2, "joint_states": 7}


def _demo(data, name: str, length: int, rng, dims: dict[str, int], cams: dict[str, tuple[int, int]]) -> dict:
    demo = data.create_group(name)
    demo.attrs["num_samples"] = length
    arrays = {"actions": rng.uniform(-1, 1, (length, 7)).astype(np.float32)}
    demo.create_dataset("actions", data=arrays["actions"])
    demo.create_dataset("rewards", data=np.zeros(length))
    demo.create_dataset("dones", data=np.zeros(length, np.int64))
    demo.create_dataset("states", data=rng.normal(size=(length, 12)))
    obs = demo.create_group("obs")
    for key, dim in dims.items():
        arrays[key] = rng.normal(size=(length, dim)).astype(np.float64)  # robomimic stores float64 obs
        obs.create_dataset(key, data=arrays[key])
    for cam, (h, w) in cams.items():
        arrays[cam] = rng.integers(0, 256, (length, h, w, 3), dtype=np.uint8)
        obs.create_dataset(cam, data=arrays[cam])
    return arrays


def write_robomimic(path: Path, lengths: dict[str, int], seed: int = 0) -> dict[str, dict]:
    """A robomimic image.hdf5 (Lift, OSC_POSE) with demos `lengths`; returns {demo: {dataset: array}}."""
    rng = np.random.default_rng(seed)
    env_args = {"env_name": "Lift", "env_type": 1,
                "env_kwargs": {"controller_configs": {"type": "OSC_POSE", "control_delta": True}}}
    cams = {"agentview_image": (12, 16), "robot0_eye_in_hand_image": (8, 8)}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = sum(lengths.values())
        out = {name: _demo(data, name, n, rng, ROBOMIMIC_DIMS, cams) for name, n in lengths.items()}
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array([n.encode() for n in lengths]))
    return out


def write_libero(path: Path, lengths: dict[str, int], instruction: str | None,
                 seed: int = 0) -> dict[str, dict]:
    """A LIBERO task file (problem_info only when `instruction`); returns {demo: {dataset: array}}."""
    rng = np.random.default_rng(seed)
    cams = {"agentview_rgb": (16, 16), "eye_in_hand_rgb": (16, 16)}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation",
                                             "env_kwargs": {"controller_configs": {"type": "OSC_POSE"}}})
        data.attrs["macros_image_convention"] = "opengl"
        if instruction is not None:
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen_tabletop_manipulation",
                                                     "domain_name": "robosuite",
                                                     "language_instruction": instruction})
        data.attrs["bddl_file_name"] = "chiliocosm/bddl_files/libero_10/task.bddl"
        out = {name: _demo(data, name, n, rng, LIBERO_DIMS, cams) for name, n in lengths.items()}
    return out


def test_robomimic_round_trip(tmp_path):
    src = tmp_path / "image.hdf5"
    lengths = {"demo_0": 5, "demo_10": 4, "demo_2": 6, "demo_1": 3}
    arrays = write_robomimic(src, lengths)
    manifest = convert("hdf5", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False,
                       episodes_per_shard=3)
    _, episodes = read_back(tmp_path / "out")

    assert list(episodes) == [f"image__demo_{k}" for k in (0, 1, 2, 10)]  # numeric demo order
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["action_dim"], emb["fps"]) == ("robomimic", 9, 7, 20.0)
    assert emb["action_space"] == "osc_pose" and emb["action_names"][-1] == "gripper"
    assert emb["state_names"][:3] == ["eef_x", "eef_y", "eef_z"] and len(emb["state_names"]) == 9
    assert [(c["name"], c["height"], c["width"], c["codec"]) for c in emb["cameras"]] == [
        ("agentview_image", 12, 16, "png"), ("robot0_eye_in_hand_image", 8, 8, "png")]
    assert manifest["num_episodes"] == 4 and manifest["num_frames"] == sum(lengths.values())
    assert manifest["tasks"] == ["Lift"] and manifest["instructions"] == {"Lift": {"train": ["Lift"]}}
    assert manifest["provenance"]["files"]["image"]["env_args"]["env_name"] == "Lift"
    assert manifest["provenance"]["flavor"] == "robomimic"
    for name, src_arrays in arrays.items():
        ep = episodes[f"image__{name}"]
        state = np.concatenate([src_arrays[k] for k in ROBOMIMIC_STATE], axis=1).astype(np.float32)
        np.testing.assert_array_equal(ep["state"], state)
        np.testing.assert_array_equal(ep["action"], src_arrays["actions"])
        for cam in ("agentview_image", "robot0_eye_in_hand_image"):
            np.testing.assert_array_equal(ep["frames"][cam], src_arrays[cam])
        meta = ep["meta"]
        assert meta["segments"] == [{"start": 0, "end": lengths[name], "instruction": "Lift"}]
        assert (meta["task"], meta["demo"], meta["length"]) == ("Lift", name, lengths[name])


def test_libero_directory(tmp_path):
    src = tmp_path / "libero_10"
    src.mkdir()
    stove = write_libero(src / "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5",
                         {"demo_0": 4, "demo_1": 3}, "turn on the stove and put the moka pot on it", seed=1)
    ketchup = write_libero(src / "LIVING_ROOM_SCENE2_pick_up_the_ketchup_and_put_it_in_the_basket_demo.hdf5",
                           {"demo_0": 5}, None, seed=2)
    opts = ConvertOptions(codec="png", keys={"state": "ee_pos,joint_states", "flip": "agentview_rgb",
                                                    "rotate180": "eye_in_hand_rgb"})
    manifest = convert("hdf5", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")

    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["fps"]) == ("libero", 10, 20.0)
    assert [c["name"] for c in emb["cameras"]] == ["agentview_rgb", "eye_in_hand_rgb"]
    assert manifest["dataset"] == "libero_10"
    stove_task = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"
    ketchup_task = "LIVING_ROOM_SCENE2_pick_up_the_ketchup_and_put_it_in_the_basket"
    assert manifest["tasks"] == [stove_task, ketchup_task]
    assert manifest["instructions"][stove_task]["train"] == ["turn on the stove and put the moka pot on it"]
    assert manifest["instructions"][ketchup_task]["train"] == ["pick up the ketchup and put it in the basket"]
    prov = manifest["provenance"]
    assert prov["files"][f"{stove_task}_demo"]["macros_image_convention"] == "opengl"
    assert prov["image_fixes"] == {"flip": ["agentview_rgb"], "rotate180": ["eye_in_hand_rgb"]}
    assert prov["key_map"]["cameras"] == "agentview_rgb,eye_in_hand_rgb"
    assert len(episodes) == 3
    for task, arrays in ((stove_task, stove), (ketchup_task, ketchup)):
        for name, a in arrays.items():
            ep = episodes[f"{task}_demo__{name}"]
            np.testing.assert_array_equal(ep["state"], np.concatenate([a["ee_pos"], a["joint_states"]], 1)
                                          .astype(np.float32))
            np.testing.assert_array_equal(ep["action"], a["actions"])
            frames = ep["frames"]
            np.testing.assert_array_equal(frames["agentview_rgb"], a["agentview_rgb"][:, ::-1])  # flipped
            np.testing.assert_array_equal(frames["eye_in_hand_rgb"], a["eye_in_hand_rgb"][:, ::-1, ::-1])
            assert ep["meta"]["task"] == task
            assert ep["meta"]["instruction"] == manifest["instructions"][task]["train"][0]


def test_defaults_skip_absent_cameras_and_limit(tmp_path):
    """A low-dim robomimic file has no images: the default cameras are dropped, not an error."""
    src = tmp_path / "low_dim.hdf5"
    with h5py.File(src, "w") as f:
        data = f.create_group("data")
        rng = np.random.default_rng(0)
        arrays = {n: _demo(data, n, 4, rng, ROBOMIMIC_DIMS, {}) for n in ("demo_0", "demo_1", "demo_2")}
    opts = ConvertOptions(codec="png", limit=2, instruction="lift the cube", embodiment="panda", fps=10,
                          keys={"state": "object"})
    manifest = convert("hdf5", src, tmp_path / "out", opts, progress=False)
    _, episodes = read_back(tmp_path / "out")
    assert list(episodes) == ["low_dim__demo_0", "low_dim__demo_1"]
    assert manifest["embodiment"]["cameras"] == [] and manifest["embodiment"]["name"] == "panda"
    assert manifest["embodiment"]["fps"] == 10.0 and manifest["tasks"] == ["low_dim"]
    np.testing.assert_array_equal(episodes["low_dim__demo_1"]["state"],
                                  arrays["demo_1"]["object"].astype(np.float32))
    assert episodes["low_dim__demo_0"]["meta"]["instruction"] == "lift the cube"


def test_name_instruction():
    assert name_instruction("KITCHEN_SCENE3_turn_on_the_stove_demo") == "turn on the stove"
    assert name_instruction("LIVING_ROOM_SCENE2_put_both_the_soup_demo") == "put both the soup"
    assert name_instruction("open_the_middle_drawer_demo") == "open the middle drawer"
    assert name_instruction("low_dim") is None


def test_missing_key_names_file_and_key(tmp_path):
    src = tmp_path / "image.hdf5"
    write_robomimic(src, {"demo_0": 3, "demo_1": 3})
    with h5py.File(src, "a") as f:
        del f["data/demo_1/obs/robot0_eef_quat"]
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"image\.hdf5 \[data/demo_1/obs/robot0_eef_quat\]: missing"):
        convert("hdf5", src, out, ConvertOptions(codec="png"), progress=False)
    assert not out.exists()
    with pytest.raises(ConvertError, match=r"\[data/demo_0/obs/wrist\]: missing"):  # named cameras must exist
        convert("hdf5", src, out, ConvertOptions(codec="png", keys={"cameras": "wrist"}), progress=False)
    assert not out.exists()


def test_ragged_episode(tmp_path):
    src = tmp_path / "image.hdf5"
    write_robomimic(src, {"demo_0": 3, "demo_1": 4})
    with h5py.File(src, "a") as f:
        del f["data/demo_1/obs/robot0_gripper_qpos"]
        f["data/demo_1/obs"].create_dataset("robot0_gripper_qpos", data=np.zeros((3, 2)))
    out = tmp_path / "out"
    message = r"\[data/demo_1/obs/robot0_gripper_qpos\]: has 3 frames, actions 4"
    with pytest.raises(ConvertError, match=message):
        convert("hdf5", src, out, ConvertOptions(codec="png"), progress=False)
    assert not out.exists()


def test_bad_values_mid_stream_leave_nothing(tmp_path):
    """NaN in the last demo surfaces only while writing; the half-written dataset is removed."""
    src = tmp_path / "image.hdf5"
    write_robomimic(src, {"demo_0": 3, "demo_1": 3, "demo_2": 3})
    with h5py.File(src, "a") as f:
        f["data/demo_2/actions"][1, 0] = np.nan
    out = tmp_path / "out"
    with pytest.raises(ConvertError, match=r"\[data/demo_2/actions\]: contains NaN"):
        convert("hdf5", src, out, ConvertOptions(codec="png"), progress=False, episodes_per_shard=1)
    assert not out.exists() and list(tmp_path.iterdir()) == [src]


def test_not_hdf5_and_unknown_flip(tmp_path):
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    with pytest.raises(ConvertError, match=r"bad\.hdf5: cannot be read as HDF5"):
        convert("hdf5", bad, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    src = tmp_path / "image.hdf5"
    write_robomimic(src, {"demo_0": 3})
    with pytest.raises(ValueError, match="flip/rotate180 name"):
        convert("hdf5", src, tmp_path / "out", ConvertOptions(codec="png", keys={"rotate180": "nope"}),
                progress=False)
    assert not (tmp_path / "out").exists()
