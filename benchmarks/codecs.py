"""Camera-frame codec benchmark: bytes per frame, decode and encode frames/s, error (JSON on stdout).

    python benchmarks/codecs.py [--tasks pick-place-v3,...] [--cameras corner2,gripperPOV] [--size 128]

Renders one fresh scripted-expert MetaWorld episode per task (fast offscreen flags) and, per codec setting,
encodes each camera's frames into one file (`dit_policy.data.codecs`) and decodes whole files back, single
process and single thread, as the training stream does per episode. Also reports the render rate with and
without the fast flags (no multisampling, shadows or reflections).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from dit_policy.data.codecs import DEFAULT_OPTS, decode_frames, encode_frames  # noqa: E402
from dit_policy.envs import metaworld_env as mw  # noqa: E402

SETTINGS: list[tuple[str, dict]] = [  # the first h264 and jpeg rows are the defaults (DEFAULT_OPTS)
    ("h264", {}),
    ("h264", {"crf": 23}),
    ("h264", {"x264_params": None}),  # mbtree on: smaller, but not reproducible (see codecs.DEFAULT_OPTS)
    ("h264", {"crf": 20, "preset": "medium", "tune": None, "x264_params": None}),  # x264's defaults
    ("h264", {"pix_fmt": "yuv444p"}),
    ("jpeg", {}),
    ("jpeg", {"quality": 75}),
    ("jpeg", {"quality": 95}),
    ("jpeg", {"quality": 90, "subsampling": 0}),
    ("png", {}),
    ("png", {"compress_level": 6}),
]


def render_episode(task: str, cameras: list[str], size: int) -> tuple[dict[str, np.ndarray], float]:
    """Frames of one expert episode per camera (frame t before action t) and the render frames/s."""
    env, expert = mw.make_env(task, render=True), mw.make_expert(task)
    renderer = mw.make_renderer(env, cameras, size)
    obs = mw.reset(env, mw.episode_seed("eval", 0, task, 0))
    frames: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    render_s, success_at = 0.0, None
    for t in range(mw.MAX_EPISODE_STEPS):
        t0 = time.perf_counter()
        for cam, image in renderer.render().items():
            frames[cam].append(image)
        render_s += time.perf_counter() - t0
        obs, success = mw.step(env, expert.get_action(obs))
        success_at = t if success and success_at is None else success_at
        if success_at is not None and t >= success_at + 5:
            break
    renderer.close()
    n = len(frames[cameras[0]]) * len(cameras)
    return {c: np.stack(v) for c, v in frames.items()}, n / render_s


def slow_render_fps(task: str, cameras: list[str], size: int, renders: int = 4) -> float:
    env = mw.make_env(task, render=True)
    mw.reset(env, 0)
    renderer = mw.make_renderer(env, cameras, size, fast=False)
    renderer.render()  # context set-up is not throughput
    t0 = time.perf_counter()
    for _ in range(renders):
        renderer.render()
    fps = renders * len(cameras) / (time.perf_counter() - t0)
    renderer.close()
    return fps


def measure(episodes: list[np.ndarray], repeats: int) -> list[dict]:
    """Per setting: bytes/frame, decode and encode frames/s (best of `repeats`, settings interleaved so that
    load from other processes hits all alike), mean absolute error and PSNR over all frames."""
    n = sum(len(v) for v in episodes)
    files: list[list[bytes] | None] = []
    encode_s: list[float] = []
    for codec, opts in SETTINGS:
        try:
            t0 = time.perf_counter()
            files.append([encode_frames(v, codec, **opts) for v in episodes])
        except ImportError:  # h264 without PyAV
            files.append(None)
        encode_s.append(time.perf_counter() - t0)
    decode_s: list[list[float]] = [[] for _ in SETTINGS]
    for _ in range(repeats):
        for i, (codec, _) in enumerate(SETTINGS):
            if files[i] is not None:
                t0 = time.perf_counter()
                for data in files[i]:
                    decode_frames(data, codec)
                decode_s[i].append(time.perf_counter() - t0)
    rows = []
    for i, (codec, opts) in enumerate(SETTINGS):
        if files[i] is None:
            rows.append({"codec": codec, "opts": opts, "skipped": "PyAV (av) is not installed"})
            continue
        diff = np.concatenate(
            [decode_frames(d, codec).astype(np.float64) - v for d, v in zip(files[i], episodes)]
        )
        mse = float((diff**2).mean())
        rows.append(
            {
                "codec": codec,
                "opts": {**DEFAULT_OPTS[codec], **opts},
                "bytes_per_frame": round(sum(map(len, files[i])) / n),
                "decode_fps": round(n / min(decode_s[i])),
                "decode_fps_median": round(n / float(np.median(decode_s[i]))),
                "encode_fps": round(n / encode_s[i]),
                "mean_abs_error": round(float(np.abs(diff).mean()), 3),
                "psnr_db": round(10 * np.log10(255**2 / mse), 2) if mse else None,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", default="pick-place-v3,drawer-open-v3,peg-insert-side-v3")
    parser.add_argument("--cameras", default="corner2,gripperPOV")
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=7, help="decode repeats (the best one counts)")
    args = parser.parse_args()
    cameras = args.cameras.split(",")
    episodes, render_fps = [], []
    for task in args.tasks.split(","):
        frames, fps = render_episode(task, cameras, args.size)
        episodes += list(frames.values())
        render_fps.append(fps)
    result = {
        "tasks": args.tasks.split(","),
        "cameras": cameras,
        "size": args.size,
        "episode_lengths": [len(v) for v in episodes[:: len(cameras)]],
        "raw_bytes_per_frame": int(episodes[0][0].nbytes),
        "render_fps_fast": round(float(np.mean(render_fps)), 1),
        "render_fps_default": round(slow_render_fps(args.tasks.split(",")[0], cameras, args.size), 1),
        "decode_note": "whole-episode files decoded single-process, single-thread; decode_fps is the best of "
        f"{args.repeats} interleaved repeats",
        "codecs": measure(episodes, args.repeats),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
