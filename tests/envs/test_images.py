"""Camera observations: offscreen rendering, frame codecs, and camera files in MetaWorld demo shards."""

from __future__ import annotations

import importlib.util
import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from data_tools.cli import main
from data_tools.inspect_tools import validate_dataset
from data_tools.metaworld_gen import generate_metaworld
from data_tools.shards import load_manifest, shard_paths
from dit_policy.data import codecs
from dit_policy.data.codecs import decode_frames, encode_frames
from dit_policy.envs import metaworld_env as mw

HAVE_AV = importlib.util.find_spec("av") is not None
CODECS = ["jpeg", "png", pytest.param("h264", marks=pytest.mark.skipif(not HAVE_AV, reason="needs PyAV"))]
TASK = "drawer-close-v3"
CAMERAS = ["corner2", "gripperPOV"]
SIZE = 64


@pytest.fixture(scope="module")
def env():
    return mw.make_env(TASK, render=True)


@pytest.fixture(scope="module")
def clip(env) -> np.ndarray:
    """40 rendered expert steps of gripperPOV at 64 px: real frames for the codec tests (this clip made
    x264 with mbtree give different bytes on every call)."""
    renderer = mw.make_renderer(env, ["gripperPOV"], SIZE)
    expert = mw.make_expert(TASK)
    obs = mw.reset(env, 7)
    frames = []
    for _ in range(40):
        frames.append(renderer.render()["gripperPOV"])
        obs, _ = mw.step(env, expert.get_action(obs))
    renderer.close()
    return np.stack(frames)


# ---------------------------------------------------------------- rendering


def test_renderer_frames_upright_and_fast(env) -> None:
    mw.reset(env, 3)
    renderer = mw.make_renderer(env, CAMERAS, SIZE)
    import mujoco

    assert env.model.vis.quality.offsamples == 0 and env.model.vis.quality.shadowsize == 0
    assert renderer._viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] == 0
    assert renderer._viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    up, raw = renderer.render(), renderer.render(upright_corners=False)
    assert list(up) == CAMERAS
    for cam in CAMERAS:
        assert up[cam].shape == (SIZE, SIZE, 3) and up[cam].dtype == np.uint8 and up[cam].flags.c_contiguous
        assert up[cam].std() > 5  # a real picture, not a blank buffer
    # corner cameras are rolled 180 degrees in MetaWorld's XML: turned, not mirrored; gripperPOV untouched
    np.testing.assert_array_equal(up["corner2"], raw["corner2"][::-1, ::-1])
    np.testing.assert_array_equal(up["gripperPOV"], raw["gripperPOV"])
    assert not np.array_equal(up["corner2"], raw["corner2"])
    # the corner2 camera's image-up axis points at the floor, which is why it needs turning
    cam_id = mw.camera_names(env).index("corner2")
    assert env.data.cam_xmat[cam_id].reshape(3, 3)[2, 1] < -0.5
    assert mw.render(renderer)["corner2"].tobytes() == up["corner2"].tobytes()  # deterministic
    renderer.close()
    renderer.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        renderer.render()


def test_renderer_rejects_bad_cameras(env) -> None:
    assert mw.camera_names(env) == list(mw.CAMERAS)
    with pytest.raises(ValueError, match="unknown MetaWorld camera"):
        mw.make_renderer(env, ["front"], SIZE)
    with pytest.raises(ValueError, match="distinct"):
        mw.make_renderer(env, ["corner2", "corner2"], SIZE)


# ---------------------------------------------------------------- codecs


@pytest.mark.parametrize("codec", CODECS)
def test_codec_roundtrip(clip: np.ndarray, codec: str) -> None:
    data = encode_frames(clip, codec)
    assert codecs.read_header(data) == {
        "codec": codec,
        "frames": len(clip),
        "height": SIZE,
        "width": SIZE,
        "chunks": 1 if codec == "h264" else len(clip),
    }
    out = decode_frames(data, codec)
    assert out.shape == clip.shape and out.dtype == np.uint8
    err = np.abs(out.astype(np.int16) - clip).mean()
    if codec == "png":
        np.testing.assert_array_equal(out, clip)
    else:
        assert err < 6.0, f"{codec} mean abs error {err:.2f}"
    assert len(data) < clip.nbytes / (2 if codec == "png" else 5)
    assert decode_frames(data).shape == clip.shape  # the file names its own codec


@pytest.mark.parametrize("codec", CODECS)
def test_codec_is_reproducible(clip: np.ndarray, codec: str) -> None:
    """Same frames, same bytes: datasets must not depend on the worker count (x264's mbtree broke this:
    with it on, these clips gave a different file on almost every call)."""
    for crop in (64, 56, 48):
        frames = np.ascontiguousarray(clip[:, :crop, :crop])
        assert len({encode_frames(frames, codec) for _ in range(6)}) == 1, f"{crop} px"


@pytest.mark.parametrize("codec", CODECS)
def test_codec_rejects_corrupt_bytes(clip: np.ndarray, codec: str) -> None:
    data = encode_frames(clip[:4], codec)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    cases = {
        "empty": (b"", "truncated"),
        "garbage": (b"not a frames file at all", "not a frames file"),
        "truncated": (data[:-10], "truncated"),
        "padded": (data + b"\0", "padded"),
        "bit flip": (bytes(flipped), "CRC"),
    }
    for bad, match in cases.values():
        with pytest.raises(ValueError, match=match):
            decode_frames(bad, codec)
    other = "png" if codec != "png" else "jpeg"
    with pytest.raises(ValueError, match=f"holds {codec} frames, expected {other}"):
        decode_frames(data, other)


def test_codec_damage_behind_a_valid_crc_is_caught(clip: np.ndarray) -> None:
    """A file whose header and CRC are consistent but whose image bytes are not images still fails."""
    import struct
    import zlib

    head = codecs._HEADER
    payload = b"\xff\xd8 not really a jpeg"
    data = (
        head.pack(
            codecs.MAGIC, codecs.VERSION, codecs.CODEC_IDS["jpeg"], SIZE, SIZE, 1, 1, zlib.crc32(payload)
        )
        + struct.pack("<I", len(payload))
        + payload
    )
    with pytest.raises(ValueError, match="frame 0 does not decode as JPEG"):
        decode_frames(data, "jpeg")
    small = encode_frames(clip[:2, :32, :32], "png")
    with pytest.raises(ValueError, match="unknown frame codec"):
        decode_frames(small, "webp")


def test_encode_rejects_bad_frames(clip: np.ndarray) -> None:
    with pytest.raises(ValueError, match="uint8"):
        encode_frames(clip.astype(np.float32), "jpeg")
    with pytest.raises(ValueError, match=r"\[T, h, w, 3\]"):
        encode_frames(clip[0], "png")
    with pytest.raises(ValueError, match="unknown frame codec"):
        encode_frames(clip, "gif")
    with pytest.raises(ValueError, match="no '.'"):
        codecs.file_name("cam.front", "jpeg")
    assert codecs.file_name("gripperPOV", "h264") == "gripperpov.h264s"  # WebDataset lower-cases suffixes
    if HAVE_AV:
        with pytest.raises(ValueError, match="even"):
            encode_frames(clip[:, :63, :63], "h264")


# ---------------------------------------------------------------- generation


@pytest.fixture(scope="module")
def png_dataset(tmp_path_factory) -> Path:
    """1 task x 1 episode with corner2 + gripperPOV at 64 px, lossless (png) so frames compare exactly."""
    out = tmp_path_factory.mktemp("img") / "cams"
    args = f"generate metaworld --tasks {TASK} --episodes-per-task 1 --workers 1 --no-progress"
    main(
        [
            *args.split(),
            "--out",
            str(out),
            "--cameras",
            ",".join(CAMERAS),
            "--image-size",
            str(SIZE),
            "--codec",
            "png",
        ]
    )
    return out


def _expected_episode(episode: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Independent re-run of one recorded episode: states without rendering, raw (unturned) frames with."""
    env, expert = mw.make_env(TASK, render=True), mw.make_expert(TASK)
    renderer = mw.make_renderer(env, CAMERAS, SIZE)
    states, raw = [], {c: [] for c in CAMERAS}
    obs = mw.reset(env, mw.episode_seed("train", 0, TASK, episode))
    success_at = None
    for t in range(mw.MAX_EPISODE_STEPS):
        for cam, image in renderer.render(upright_corners=False).items():
            raw[cam].append(image)
        states.append(obs)
        obs, success = mw.step(env, np.clip(expert.get_action(obs), -1, 1).astype(np.float32))
        success_at = t if success and success_at is None else success_at
        if success_at is not None and t == success_at + 5:
            break
    renderer.close()
    return np.stack(states), {c: np.stack(v) for c, v in raw.items()}


@pytest.mark.slow
def test_generate_cameras_roundtrip(png_dataset: Path) -> None:
    manifest = load_manifest(png_dataset)
    assert manifest["embodiment"]["cameras"] == [
        {"name": "corner2", "height": SIZE, "width": SIZE, "codec": "png", "file": "corner2.pngs"},
        {"name": "gripperPOV", "height": SIZE, "width": SIZE, "codec": "png", "file": "gripperpov.pngs"},
    ]
    assert {k: v for k, v in manifest["embodiment"].items() if k != "cameras"} == {
        k: v for k, v in mw.EMBODIMENT.items() if k != "cameras"
    }
    assert manifest["provenance"]["render"]["rotated_180"] == ["corner2"]
    samples = list(wds.WebDataset(shard_paths(png_dataset), shardshuffle=False))
    assert len(samples) == 1
    sample = samples[0]
    assert set(sample) - {"__key__", "__url__", "__local_path__"} == {
        "meta.json",
        "state.npy",
        "action.npy",
        "corner2.pngs",
        "gripperpov.pngs",
    }
    state = np.load(io.BytesIO(sample["state.npy"]))
    meta = json.loads(sample["meta.json"])
    want_state, raw = _expected_episode(meta["episode"])
    np.testing.assert_array_equal(state, want_state)  # rendering does not disturb the rollout
    for cam in manifest["embodiment"]["cameras"]:
        frames = decode_frames(sample[cam["file"]], cam["codec"])
        assert frames.dtype == np.uint8 and frames.shape == (len(state), SIZE, SIZE, 3)
        assert len(state) == meta["length"]
        expected = raw[cam["name"]][:, ::-1, ::-1] if cam["name"] == "corner2" else raw[cam["name"]]
        np.testing.assert_array_equal(frames, expected)  # frame t is the upright view of state t
        assert not np.array_equal(frames[0], frames[-1])  # the scene moves
    assert not np.array_equal(decode_frames(sample["corner2.pngs"])[0], raw["corner2"][0])


def _rewrite_member(shard: Path, name: str, change) -> None:
    members = []
    with tarfile.open(shard) as tf:
        for m in tf:
            data = tf.extractfile(m).read()
            members.append((m, change(data) if m.name == name else data))
    with tarfile.open(shard, "w", format=tarfile.PAX_FORMAT) as tf:
        for m, data in members:
            m.size = len(data)
            tf.addfile(m, io.BytesIO(data))


@pytest.mark.slow
def test_validate_checks_camera_files(png_dataset: Path, tmp_path: Path, capsys) -> None:
    report = validate_dataset(png_dataset)
    assert report.ok, report.problems
    assert report.frames == load_manifest(png_dataset)["num_frames"]
    bad = tmp_path / "bad"
    shutil.copytree(png_dataset, bad)
    key = next(iter(wds.WebDataset(shard_paths(bad), shardshuffle=False)))["__key__"]

    def flip(data: bytes) -> bytes:
        out = bytearray(data)
        out[len(out) // 2] ^= 0x5A
        return bytes(out)

    _rewrite_member(bad / "shard-000000.tar", f"{key}.corner2.pngs", flip)
    report = validate_dataset(bad)
    sample_problems = [(w, r) for w, r in report.problems if key in w]  # the others: frames not counted
    assert len(sample_problems) == 1
    where, reason = sample_problems[0]
    assert reason.startswith("corner2.pngs does not decode") and "CRC" in reason
    _rewrite_member(bad / "shard-000000.tar", f"{key}.gripperpov.pngs", lambda d: d[: len(d) // 3])
    reasons = [r for _, r in validate_dataset(bad).problems]
    assert any(r.startswith("gripperpov.pngs does not decode") and "truncated" in r for r in reasons)
    with pytest.raises(SystemExit) as exc:
        main(["validate", str(bad)])
    assert exc.value.code == 1 and "CORRUPT" in capsys.readouterr().out
    # a frames file of the wrong length is caught too
    _rewrite_member(
        bad / "shard-000000.tar",
        f"{key}.corner2.pngs",
        lambda d: encode_frames(np.zeros((3, SIZE, SIZE, 3), np.uint8), "png"),
    )
    reasons = [r for _, r in validate_dataset(bad).problems]
    assert any(r.startswith("corner2.pngs holds uint8 [3, 64, 64, 3], expected uint8 [") for r in reasons)
    # and a manifest whose camera list is malformed
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["embodiment"]["cameras"][0]["codec"] = "webp"
    (bad / "manifest.json").write_text(json.dumps(manifest))
    assert any("unknown codec 'webp'" in r for w, r in validate_dataset(bad).problems if w == "manifest.json")


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_AV, reason="needs PyAV")
def test_generate_default_codec(tmp_path: Path) -> None:
    out = tmp_path / "h264"
    manifest = generate_metaworld(
        out,
        episodes_per_task=1,
        workers=1,
        progress=False,
        tasks=["reach-v3"],
        cameras=["gripperPOV"],
        image_size=SIZE,
    )
    assert codecs.DEFAULT_CODEC == "h264"
    assert manifest["embodiment"]["cameras"] == [
        {"name": "gripperPOV", "height": SIZE, "width": SIZE, "codec": "h264", "file": "gripperpov.h264s"}
    ]
    sample = next(iter(wds.WebDataset(shard_paths(out), shardshuffle=False).decode()))
    frames = decode_frames(sample["gripperpov.h264s"], "h264")
    assert frames.shape == (len(sample["state.npy"]), SIZE, SIZE, 3) and frames.dtype == np.uint8
    assert validate_dataset(out).ok


def test_generate_rejects_bad_camera_args(tmp_path: Path) -> None:
    out = tmp_path / "x"
    with pytest.raises(SystemExit, match="dit-data: error: cameras must be distinct MetaWorld cameras"):
        args = f"generate metaworld --tasks {TASK} --episodes-per-task 1 --cameras corner2,front"
        main([*args.split(), "--out", str(out)])
    with pytest.raises(ValueError, match="image_size"):
        generate_metaworld(out, episodes_per_task=1, tasks=[TASK], cameras=["corner2"], image_size=4)
    if HAVE_AV:
        with pytest.raises(ValueError, match="even"):
            generate_metaworld(out, episodes_per_task=1, tasks=[TASK], cameras=["corner2"], image_size=65)
    assert not out.exists()
