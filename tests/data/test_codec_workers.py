"""h264 camera frames decode in forked DataLoader workers after the training process itself decoded some.

PyAV caches one swscale reformatter per thread, by default with a slice-thread pool. A worker forked after
the parent had converted a frame inherited that pool without its threads and hung forever in its first
conversion (found by the config sweep of tests/test_configs_all.py in a full run: the image config's
DataLoader workers deadlocked once earlier tests had decoded h264 in the pytest process). The check runs in a
subprocess, so a regression fails here instead of hanging the suite.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

from tests.conftest import REPO

SCRIPT = textwrap.dedent("""
    import sys
    from pathlib import Path

    import numpy as np

    from data_tools.shards import Episode, load_manifest, read_dataset, write_dataset
    from dit_policy.data.codecs import encode_frames, file_name
    from dit_policy.data.mixture import build_stream, embodiments_and_normalizers
    from dit_policy.data.stream import make_loader

    root, rng = Path(sys.argv[1]), np.random.default_rng(0)
    t, y, x, c = np.ogrid[:12, :32, :32, :3]
    frames = (20 + 3 * x + 3 * y + 5 * t + 20 * c).astype(np.uint8)  # (12, 32, 32, 3)
    meta = {"dataset": "cam", "embodiment": "cam", "task": "t", "fps": 10, "instruction": "go",
            "segments": [{"start": 0, "end": 12, "instruction": "go"}]}
    episodes = [Episode(f"cam__{i}", meta, rng.normal(size=(12, 3)).astype(np.float32),
                        rng.uniform(-1, 1, (12, 2)).astype(np.float32),
                        {file_name("front", "h264"): encode_frames(frames, "h264")}) for i in range(4)]
    emb = {"name": "cam", "state_dim": 3, "action_dim": 2, "state_names": ["a", "b", "c"], "action_names": ["u", "v"],
           "fps": 10, "action_space": "joint",
           "cameras": [{"name": "front", "height": 32, "width": 32, "codec": "h264", "file": file_name("front", "h264")}]}
    write_dataset(root, iter(episodes), embodiment=emb, dataset_name="cam", tasks=["t"],
                  instructions={"t": {"train": ["go"], "heldout": []}}, provenance={"generator": "test"},
                  episodes_per_shard=1)
    _, decoded = read_dataset(root)  # this process decodes every h264 file first, as inspecting a dataset does
    assert all(ep["frames"]["front"].shape == frames.shape for ep in decoded.values())
    manifest = load_manifest(root)
    _, norms = embodiments_and_normalizers([manifest], "mean_std", "min_max")
    stream = build_stream([str(root)], [manifest], [1.0], "weights", norms, ["cam"], 1, 4, 8, 20, seed=0,
                          cameras=["front"])
    batches = iter(make_loader(stream, 2))  # two forked workers, each decoding h264
    for _ in range(4):
        assert next(batches)["obs"]["images"]["front"].shape == (8, 1, 3, 32, 32)
    print("decoded in workers")
""")


def test_h264_decodes_in_forked_workers_after_the_parent_decoded(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    # its own session, so that a hang is ended with its (deadlocked) workers, not just the script
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp_path / "cam")], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=300)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError("DataLoader workers hung decoding h264 (PyAV reformatter inherited across fork)") \
            from None
    assert proc.returncode == 0, err[-3000:]
    assert out.strip().endswith("decoded in workers")
