"""`convert rlds`: RLDS episodes in TFDS TFRecord files (tf.Example with flattened `steps/...` keys), written
here with the `tfrecord` package's own writer, convert without TensorFlow: values round-trip (png frames
losslessly), CRCs are checked, and a flipped or torn record is named."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from data_tools.convert import ConvertError, ConvertOptions, convert
from data_tools.shards import read_dataset as read_back

tfrecord = pytest.importorskip("tfrecord")
from tfrecord.writer import TFRecordWriter  # noqa: E402

LENGTHS = [(4, 5), (6,)]  # episodes per file: two files, three episodes
S, A = 7, 4
TEXTS = ["put the eggplant in the basket", "open the drawer"]


def _png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def write_rlds(root, lengths=LENGTHS, with_wrist: bool = True, change_at: int | None = None) -> list[dict]:
    """An RLDS dataset dir in TFDS's layout; returns the episodes' arrays in file/record order."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "features.json").write_text("{}")  # TFDS metadata, not read
    rng = np.random.default_rng(0)
    truth = []
    for f, eps in enumerate(lengths):
        writer = TFRecordWriter(str(root / f"toy-train.tfrecord-{f:05d}-of-{len(lengths):05d}"))
        for t in eps:
            ep = {"state": rng.normal(size=(t, S)).astype(np.float32),
                  "action": rng.uniform(-1, 1, (t, A)).astype(np.float32),
                  "image": rng.integers(0, 256, (t, 16, 12, 3), dtype=np.uint8),
                  "wrist_image": rng.integers(0, 256, (t, 8, 8, 3), dtype=np.uint8),
                  "text": [TEXTS[len(truth) % 2]] * t}
            if change_at is not None:
                ep["text"] = [TEXTS[0]] * change_at + [TEXTS[1]] * (t - change_at)
            datum = {
                "steps/observation/state": (ep["state"].reshape(-1).tolist(), "float"),
                "steps/action": (ep["action"].reshape(-1).tolist(), "float"),
                "steps/observation/image": ([_png(x) for x in ep["image"]], "byte"),
                "steps/language_instruction": ([s.encode() for s in ep["text"]], "byte"),
                "steps/is_first": ([1] + [0] * (t - 1), "int"),
                "steps/is_last": ([0] * (t - 1) + [1], "int"),
                "steps/reward": ([0.0] * (t - 1) + [1.0], "float"),
                "episode_metadata/file_path": (b"/data/raw/ep.h5", "byte"),
            }
            if with_wrist:
                datum["steps/observation/wrist_image"] = ([_png(x) for x in ep["wrist_image"]], "byte")
            writer.write(datum)
            truth.append(ep)
        writer.close()
    return truth


def test_rlds_round_trip(tmp_path):
    src = tmp_path / "toy_rlds"
    truth = write_rlds(src)
    manifest = convert("rlds", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["action_dim"]) == ("toy_rlds", S, A)
    assert [c["name"] for c in emb["cameras"]] == ["image", "wrist_image"]
    assert [(c["height"], c["width"]) for c in emb["cameras"]] == [(16, 12), (8, 8)]
    assert manifest["num_episodes"] == 3 and manifest["num_frames"] == 15
    assert manifest["tasks"] == TEXTS and manifest["instructions"][TEXTS[1]] == {"train": [TEXTS[1]]}
    assert manifest["provenance"]["source_files"] == 2 and manifest["provenance"]["format"] == "rlds"
    _, episodes = read_back(tmp_path / "out")
    assert len(episodes) == 3
    for ep, want in zip(episodes.values(), truth):
        np.testing.assert_array_equal(ep["state"], want["state"])  # float32 in, float32 out: a copy
        np.testing.assert_array_equal(ep["action"], want["action"])
        np.testing.assert_array_equal(ep["frames"]["image"], want["image"])  # png: lossless
        np.testing.assert_array_equal(ep["frames"]["wrist_image"], want["wrist_image"])
        assert ep["meta"]["instruction"] == want["text"][0]


def test_rlds_key_overrides_limit_and_segments(tmp_path):
    src = tmp_path / "toy_rlds"
    truth = write_rlds(src, lengths=[(6, 5)], with_wrist=False, change_at=2)
    opts = ConvertOptions(codec="png", limit=1, embodiment="widowx", fps=5.0,
                          keys={"state": "steps/observation/state,steps/reward", "cameras": ""})
    manifest = convert("rlds", src, tmp_path / "out", opts, progress=False)
    emb = manifest["embodiment"]
    assert (emb["name"], emb["state_dim"], emb["fps"], emb["cameras"]) == ("widowx", S + 1, 5.0, [])
    (ep,) = read_back(tmp_path / "out")[1].values()
    np.testing.assert_array_equal(ep["state"][:, :S], truth[0]["state"])
    assert ep["meta"]["segments"] == [{"start": 0, "end": 2, "instruction": TEXTS[0]},
                                      {"start": 2, "end": 6, "instruction": TEXTS[1]}]
    assert manifest["tasks"] == TEXTS


def _flip(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x04
    path.write_bytes(bytes(data))


def test_rlds_corrupt_records_are_named_and_nothing_is_written(tmp_path):
    src = tmp_path / "toy_rlds"
    write_rlds(src)
    first = sorted(src.glob("*.tfrecord*"))[0]
    size = first.stat().st_size
    _flip(first, size - 40)  # inside the second record's data: found while converting, before any install
    with pytest.raises(ConvertError, match=r"toy-train.tfrecord-00000-of-00002: record 1 at byte \d+ is corrupt: "
                                           "its data CRC"):
        convert("rlds", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    assert not (tmp_path / "out").exists()
    _flip(first, size - 40)  # undone
    _flip(first, 2)  # the first record's length field
    with pytest.raises(ConvertError, match="record 0 at byte 0 is corrupt: its length CRC"):
        convert("rlds", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    _flip(first, 2)
    first.write_bytes(first.read_bytes()[:-10])  # torn at the end
    with pytest.raises(ConvertError, match="record 1 at byte \\d+ is torn"):
        convert("rlds", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("keys", "match"), [
    ({"action": "steps/act"}, r"\[steps/act\]: record 0: missing"),
    ({"cameras": "steps/observation/depth"}, r"\[steps/observation/depth\]: record 0: 0 frames for 4 steps"),
    ({"is_first": "steps/nope", "instruction": "steps/nope2"}, "cannot tell the episode length"),
])
def test_rlds_bad_keys_are_one_line(tmp_path, keys, match):
    src = tmp_path / "toy_rlds"
    write_rlds(src, lengths=[(4,)])
    with pytest.raises(ConvertError, match=match) as err:
        convert("rlds", src, tmp_path / "out", ConvertOptions(codec="png", keys=keys), progress=False)
    assert "\n" not in str(err.value)


def test_rlds_ragged_step_key_is_named(tmp_path):
    src = tmp_path / "toy_rlds"
    src.mkdir()
    writer = TFRecordWriter(str(src / "bad.tfrecord"))
    writer.write({"steps/is_first": ([1, 0, 0], "int"), "steps/action": ([0.0] * 7, "float"),
                  "steps/observation/state": ([0.0] * 6, "float"), "steps/language_instruction": ([b"x"] * 3, "byte")})
    writer.close()
    with pytest.raises(ConvertError, match=r"\[steps/action\]: record 0: 7 values for 3 steps"):
        convert("rlds", src, tmp_path / "out", ConvertOptions(codec="png"), progress=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConvertError, match=r"no \*\.tfrecord\* files"):
        convert("rlds", empty, tmp_path / "out2", ConvertOptions(codec="png"), progress=False)
