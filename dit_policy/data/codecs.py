"""Compressed camera frames: one file holds one camera's frames of one episode.

    encode_frames(frames uint8 [T, h, w, 3], codec, **opts) -> bytes
    decode_frames(data, codec) -> uint8 [T, h, w, 3]

Codecs (measured in `benchmarks/codecs.py` on rendered MetaWorld episodes at 128 px):

    h264   one MP4/H.264 stream per file (PyAV: `pip install av`); the default: as fast or faster to
           decode than JPEG at 128 px and ~15x smaller; lossy (4:2:0 chroma); yuv420p needs even h, w
    jpeg   per-frame JPEG (Pillow / libjpeg-turbo), lossy; independent frames, 10x faster to encode
    png    per-frame PNG (Pillow / zlib), lossless; ~50x larger than h264 and the slowest to decode

Every file is the same container (little-endian), so a file names its own codec and shape and any
damage is caught by a CRC-32 before a decoder sees it:

    magic b"DITF" | u8 version | u8 codec id | u16 h | u16 w | u32 T | u32 n_chunks | u32 crc32(payload)
    | n_chunks x u32 chunk sizes | payload (the chunks back to back)

`jpeg`/`png` store one chunk per frame; `h264` stores one chunk, a complete MP4 file. Decoding raises
ValueError naming the problem for any file that is truncated, damaged, of another codec or of the wrong
shape.
"""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np

MAGIC = b"DITF"
VERSION = 1
_HEADER = struct.Struct("<4sBBHHIII")  # magic, version, codec id, h, w, T, n_chunks, crc32
CODEC_IDS: dict[str, int] = {"jpeg": 1, "png": 2, "h264": 3}
# File extension of each codec; a sample's file is `file_name(camera, codec)` = `<camera lower-cased>.<ext>`
# (WebDataset splits at the first dot, so the sample dict key is e.g. "corner2.h264s"). WebDataset's default
# decoders leave all of these as bytes.
CODEC_EXT: dict[str, str] = {"jpeg": "jpgs", "png": "pngs", "h264": "h264s"}
DEFAULT_CODEC = "h264"
DEFAULT_OPTS: dict[str, dict] = {
    "jpeg": {"quality": 90},
    "png": {"compress_level": 1},
    # mbtree=0: with x264's macroblock-tree rate control on, the x264 in PyAV's wheels gives different bytes
    # for the same frames from call to call at many sizes (64, 80, 96, 160 px; it reads uninitialised
    # memory), so datasets would depend on the worker count. Off, output is reproducible; files grow ~40%.
    "h264": {
        "crf": 20,
        "preset": "fast",
        "tune": "fastdecode",
        "pix_fmt": "yuv420p",
        "fps": 80,
        "x264_params": "mbtree=0",
    },
}


def _check_codec(codec: str) -> None:
    if codec not in CODEC_IDS:
        raise ValueError(f"unknown frame codec {codec!r}, expected one of {sorted(CODEC_IDS)}")


def file_name(camera: str, codec: str) -> str:
    """The sample file name of `camera`'s frames in `codec`, e.g. 'corner2.h264s', 'gripperpov.h264s'.

    Lower case, because WebDataset lower-cases the file suffixes that become a sample's dict keys.
    """
    _check_codec(codec)
    if not camera or "." in camera or "/" in camera:
        raise ValueError(f"camera name {camera!r} must be non-empty and contain no '.' or '/'")
    return f"{camera.lower()}.{CODEC_EXT[codec]}"


def check_encodable(codec: str, height: int, width: int, **opts) -> None:
    """Raise ValueError now (not after hours of rendering) if `codec` cannot encode h x w frames here."""
    _check_codec(codec)
    if not (0 < height <= 65535 and 0 < width <= 65535):
        raise ValueError(f"frame size {height}x{width} is out of range")
    if codec == "h264":
        try:
            _import_av()
        except ImportError as e:
            raise ValueError(str(e)) from None
        if {**DEFAULT_OPTS[codec], **opts}.get("pix_fmt") == "yuv420p" and (height % 2 or width % 2):
            raise ValueError(f"h264 with yuv420p needs an even frame height and width, got {height}x{width}")


def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or 0 in frames.shape:
        raise ValueError(
            f"frames must be uint8 [T, h, w, 3] with T, h, w > 0, got {frames.dtype} {list(frames.shape)}"
        )
    if max(frames.shape[1:3]) > 65535:
        raise ValueError(f"frames of {frames.shape[1]}x{frames.shape[2]} px are too large")
    return frames


def _pillow_encode(frames: np.ndarray, fmt: str, opts: dict) -> list[bytes]:
    from PIL import Image

    chunks = []
    for frame in frames:
        buf = io.BytesIO()
        Image.fromarray(frame, "RGB").save(buf, format=fmt, **opts)
        chunks.append(buf.getvalue())
    return chunks


def _h264_encode(
    frames: np.ndarray,
    crf: int = 20,
    preset: str = "fast",
    tune: str | None = "fastdecode",
    pix_fmt: str = "yuv420p",
    fps: int = 80,
    threads: int = 1,
    x264_params: str | None = "mbtree=0",
) -> list[bytes]:
    av = _import_av()
    t, h, w, _ = frames.shape
    if pix_fmt == "yuv420p" and (h % 2 or w % 2):
        raise ValueError(f"h264 with yuv420p needs even frame height and width, got {h}x{w}")
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        stream.codec_context.thread_count = threads
        stream.options = {
            "crf": str(crf),
            "preset": preset,
            **({"tune": tune} if tune else {}),
            **({"x264-params": x264_params} if x264_params else {}),
        }
        for i, frame in enumerate(frames):
            video_frame = av.VideoFrame.from_ndarray(frame, format="rgb24")
            video_frame.pts = i  # in the stream's 1/fps time base
            container.mux(stream.encode(video_frame))
        container.mux(stream.encode())  # flush the encoder's delayed frames
    return [buf.getvalue()]


def _import_av():
    try:
        import av
    except ImportError:
        raise ImportError("the h264 frame codec needs PyAV: pip install av") from None
    return av


def encode_frames(frames: np.ndarray, codec: str = DEFAULT_CODEC, **opts) -> bytes:
    """One file holding `frames` (uint8 [T, h, w, 3]) in `codec`; `opts` override `DEFAULT_OPTS[codec]`.

    jpeg: quality (1-95), subsampling (Pillow: 0 = 4:4:4, 2 = 4:2:0). png: compress_level (0-9).
    h264: crf (0 = lossless .. 51), preset and tune (x264), pix_fmt (yuv420p or yuv444p), fps, threads,
    x264_params (x264's "key=value:..." string).
    """
    _check_codec(codec)
    frames = _check_frames(frames)
    opts = {**DEFAULT_OPTS[codec], **opts}
    if codec == "jpeg":
        chunks = _pillow_encode(frames, "JPEG", opts)
    elif codec == "png":
        chunks = _pillow_encode(frames, "PNG", opts)
    else:
        chunks = _h264_encode(frames, **opts)
    payload = b"".join(chunks)
    t, h, w, _ = frames.shape
    header = _HEADER.pack(MAGIC, VERSION, CODEC_IDS[codec], h, w, t, len(chunks), zlib.crc32(payload))
    return header + struct.pack(f"<{len(chunks)}I", *map(len, chunks)) + payload


def read_header(data: bytes) -> dict:
    """The container header of `data`: codec, T, h, w. Raises ValueError if it is not a frames file."""
    data = memoryview(data)
    if len(data) < _HEADER.size:
        raise ValueError(f"frames file is truncated: {len(data)} bytes, shorter than its header")
    magic, version, codec_id, h, w, t, n_chunks, _ = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ValueError(f"not a frames file (magic {bytes(magic)!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise ValueError(f"frames file version {version}, this version reads {VERSION}")
    codec = {v: k for k, v in CODEC_IDS.items()}.get(codec_id)
    if codec is None:
        raise ValueError(f"frames file has unknown codec id {codec_id}")
    return {"codec": codec, "frames": t, "height": h, "width": w, "chunks": n_chunks}


def _chunks(data: memoryview, head: dict) -> list[memoryview]:
    n = head["chunks"]
    table_end = _HEADER.size + 4 * n
    if len(data) < table_end:
        raise ValueError(f"frames file is truncated: {len(data)} bytes, its chunk table ends at {table_end}")
    sizes = struct.unpack_from(f"<{n}I", data, _HEADER.size)
    if table_end + sum(sizes) != len(data):
        raise ValueError(
            f"frames file has {len(data)} bytes, its header says {table_end + sum(sizes)} "
            f"(truncated or padded)"
        )
    crc = _HEADER.unpack_from(data)[-1]
    if zlib.crc32(data[table_end:]) != crc:
        raise ValueError("frames file is corrupt: payload CRC-32 mismatch")
    offsets = np.concatenate([[table_end], table_end + np.cumsum(sizes)])
    return [data[offsets[i] : offsets[i + 1]] for i in range(n)]


def _pillow_decode(chunks: list[memoryview], out: np.ndarray, fmt: str) -> None:
    from PIL import Image

    h, w = out.shape[1:3]
    for i, chunk in enumerate(chunks):
        try:
            with Image.open(io.BytesIO(chunk), formats=[fmt]) as im:
                if im.size != (w, h) or im.mode != "RGB":
                    raise ValueError(f"is {im.mode} {im.size[1]}x{im.size[0]}, expected RGB {h}x{w}")
                out[i] = np.asarray(im)
        except (OSError, SyntaxError, ValueError) as e:  # Pillow's errors on damaged images
            raise ValueError(f"frame {i} does not decode as {fmt} ({e})") from None


def _h264_decode(chunk: memoryview, out: np.ndarray, threads: int = 1) -> None:
    av = _import_av()
    t, h, w = out.shape[:3]
    n = 0
    try:
        with av.open(io.BytesIO(chunk), mode="r", format="mp4") as container:
            stream = container.streams.video[0]
            stream.codec_context.thread_count = threads
            for frame in container.decode(stream):
                if n >= t:
                    raise ValueError(f"video holds more than the {t} frames in its header")
                if (frame.height, frame.width) != (h, w):
                    raise ValueError(f"video frame is {frame.height}x{frame.width}, expected {h}x{w}")
                # threads=1: PyAV caches its (swscale) reformatter per thread with a slice-thread pool by
                # default; a DataLoader worker forked after this process decoded would inherit the pool without
                # its threads and hang forever in the next conversion (measured: a deadlock on every fork)
                out[n] = frame.to_ndarray(format="rgb24", threads=1)
                n += 1
    except (av.error.FFmpegError, IndexError) as e:
        raise ValueError(f"video does not decode ({type(e).__name__}: {e})") from None
    if n != t:
        raise ValueError(f"video holds {n} frames, its header says {t}")


def decode_frames(data: bytes, codec: str | None = None) -> np.ndarray:
    """Frames uint8 [T, h, w, 3] of a file from `encode_frames`; `codec` (if given) must match the file's.

    Raises ValueError naming the problem on truncated, damaged or mismatched files.
    """
    if codec is not None:
        _check_codec(codec)
    view = memoryview(data)
    head = read_header(view)
    if codec is not None and head["codec"] != codec:
        raise ValueError(f"frames file holds {head['codec']} frames, expected {codec}")
    t, h, w = head["frames"], head["height"], head["width"]
    expected_chunks = 1 if head["codec"] == "h264" else t
    if head["chunks"] != expected_chunks or min(t, h, w) == 0:
        raise ValueError(f"frames file header is inconsistent ({head})")
    chunks = _chunks(view, head)
    out = np.empty((t, h, w, 3), np.uint8)
    if head["codec"] == "h264":
        _h264_decode(chunks[0], out)
    else:
        _pillow_decode(chunks, out, head["codec"].upper())
    return out
