"""LeRobot v3.0 conversion benchmark: episodes/s and frames/s of `dit-data convert lerobot` (JSON on stdout).

    python benchmarks/convert_lerobot.py [--episodes 1000] [--frames 50] [--video] [--codec h264]

Writes a synthetic LeRobot v3.0 dataset into a temp dir (state-only by default: 14-D state and action,
10 tasks, all episodes in one data file as LeRobot packs files up to 100 MB; `--video` adds one small
camera as one mp4 per `--episodes-per-video` episodes), converts it `--repeats` times in one process
(after a warm-up) and reports the median rates (whole `convert` call, and the episode stream alone), the
time of the up-front checks, and the sizes of the source and of the shards.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import av  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from data_tools.convert import convert, converter  # noqa: E402
from data_tools.convert.common import ConvertOptions  # noqa: E402

CAM = "observation.images.top"
DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    """frames (T, h, w, 3) uint8 -> one H.264 mp4, frame i at i / fps seconds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width, stream.pix_fmt = frames.shape[1], frames.shape[2], "yuv420p"
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def build(root: Path, episodes: int, frames: int, dim: int, video: bool, size: int, per_video: int,
          fps: int = 30) -> None:
    """A synthetic LeRobot v3.0 dataset: smooth random-walk states, one of 10 tasks per episode."""
    rng = np.random.default_rng(0)
    n = episodes * frames
    episode = np.repeat(np.arange(episodes), frames)  # (N,)
    frame = np.tile(np.arange(frames), episodes)  # (N,)
    state = np.cumsum(rng.normal(scale=0.01, size=(n, dim)), axis=0).astype(np.float32)  # (N, dim)
    action = np.diff(state, axis=0, append=state[-1:]).astype(np.float32)  # (N, dim)
    task = episode % 10
    table = pa.table({
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), dim),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), dim),
        "timestamp": pa.array((frame / fps).astype(np.float32)),
        "frame_index": pa.array(frame), "episode_index": pa.array(episode), "index": pa.array(np.arange(n)),
        "task_index": pa.array(task),
    })
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / DATA.format(chunk_index=0, file_index=0))
    eps = {"episode_index": np.arange(episodes), "length": np.full(episodes, frames),
           "tasks": [[f"task number {e % 10}"] for e in range(episodes)],
           "data/chunk_index": np.zeros(episodes, int), "data/file_index": np.zeros(episodes, int),
           "dataset_from_index": np.arange(episodes) * frames,
           "dataset_to_index": np.arange(1, episodes + 1) * frames}
    features = {k: {"dtype": "float32", "shape": [dim], "names": [f"{k}_{i}" for i in range(dim)]}
                for k in ("observation.state", "action")}
    if video:
        for start in range(0, episodes, per_video):
            count = min(per_video, episodes - start)
            t = np.arange(count * frames)[:, None, None, None]
            y, x = np.arange(size)[None, :, None, None], np.arange(size)[None, None, :, None]
            pixels = ((x + 2 * y + 3 * t + 80 * np.arange(3)) % 256).astype(np.uint8)  # (T, h, w, 3) ramps
            path = root / VIDEO.format(video_key=CAM, chunk_index=0, file_index=start // per_video)
            write_video(path, pixels, fps)
        offset = (np.arange(episodes) % per_video) * frames / fps
        eps |= {f"videos/{CAM}/chunk_index": np.zeros(episodes, int),
                f"videos/{CAM}/file_index": np.arange(episodes) // per_video,
                f"videos/{CAM}/from_timestamp": offset, f"videos/{CAM}/to_timestamp": offset + frames / fps}
        features[CAM] = {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(eps), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": np.arange(10), "task": [f"task number {t}" for t in range(10)]}),
                   root / "meta/tasks.parquet")
    info = {"codebase_version": "v3.0", "robot_type": "synthetic", "fps": fps, "total_episodes": episodes,
            "total_frames": n, "total_tasks": 10, "chunks_size": 1000, "data_path": DATA,
            "video_path": VIDEO if video else None, "features": features}
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--frames", type=int, default=50, help="frames per episode")
    parser.add_argument("--dim", type=int, default=14, help="state and action dims")
    parser.add_argument("--video", action="store_true", help="add one camera (mp4s)")
    parser.add_argument("--size", type=int, default=64, help="camera height = width")
    parser.add_argument("--episodes-per-video", type=int, default=100)
    parser.add_argument("--codec", default="h264", help="shard frame codec for --video")
    parser.add_argument("--repeats", type=int, default=3, help="conversions timed; the median is reported")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src, out = Path(tmp) / "lerobot_synthetic", Path(tmp) / "shards"
        t0 = time.perf_counter()
        build(src, args.episodes, args.frames, args.dim, args.video, args.size, args.episodes_per_video)
        build_s = time.perf_counter() - t0
        opts = ConvertOptions(codec=args.codec)
        import webdataset  # noqa: F401  (the shard writer pulls in torch: a one-off import, not conversion)

        converter("lerobot").open_source(src, opts)  # warm-up: first parquet reads, page cache
        open_s, total_s, streaming = [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            converter("lerobot").open_source(src, opts)  # the up-front checks alone
            open_s.append(time.perf_counter() - t0)
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            manifest = convert("lerobot", src, out, opts, progress=False)
            total_s.append(time.perf_counter() - t0)
            streaming.append(manifest["provenance"]["episodes_per_second"])
        total = statistics.median(total_s)
        result = {
            "benchmark": "convert_lerobot",
            "episodes": manifest["num_episodes"],
            "frames": manifest["num_frames"],
            "state_dim": manifest["embodiment"]["state_dim"],
            "cameras": [f"{c['name']} {c['height']}x{c['width']} {c['codec']}"
                        for c in manifest["embodiment"]["cameras"]],
            "repeats": args.repeats,
            "episodes_per_s": round(manifest["num_episodes"] / total, 1),
            "frames_per_s": round(manifest["num_frames"] / total, 1),
            "episodes_per_s_streaming": statistics.median(streaming),
            "seconds_total_median": round(total, 3),
            "seconds_total_all": [round(t, 3) for t in total_s],
            "seconds_open_and_check_median": round(statistics.median(open_s), 3),
            "seconds_build_source": round(build_s, 2),
            "source_bytes": du(src),
            "shard_bytes": sum((out / s["path"]).stat().st_size for s in manifest["shards"]),
            "shards": len(manifest["shards"]),
        }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
