"""Fast headless offscreen rendering of named MuJoCo cameras, shared by the MetaWorld and OGBench helpers.

`CameraRenderer(model, data, cameras, size)` renders the named cameras of one MuJoCo model as uint8 RGB
[size, size, 3] images through one OpenGL context (EGL by default, so it runs on the CPU with no display),
with multisampling, shadows and reflections off (about 15x faster on the CPU). Cameras whose image-up axis
points at the floor (`upside_down`) are turned by 180 degrees. The simulator helpers wrap it as
`make_renderer(env, cameras, size)`: `metaworld_env.make_renderer`, `ogbench_env.make_renderer`.

Importing triton after an EGL context exists crashes Mesa's software driver, so the renderer imports
triton first (if it is installed).
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import sys
import weakref
from collections.abc import Iterable

import numpy as np

from dit_policy.errors import RenderError

_LIVE_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_atexit_hooked = False


def _close_live_renderers() -> None:
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


def preload_triton() -> None:
    """Import triton (if installed) before the first OpenGL context exists.

    Mesa's software EGL driver loads its own LLVM; importing triton (which torchvision, timm and
    torch._dynamo pull in) after that segfaults the process, while the other order works.
    """
    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        try:
            import triton  # noqa: F401
        except ImportError:
            pass


def model_camera_names(model) -> list[str]:
    """Names of the cameras of a MuJoCo `model`, in model order."""
    import mujoco

    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]


class CameraRenderer:
    """Renders named cameras of one MuJoCo model offscreen as uint8 RGB [size, size, 3] images.

    One OpenGL context (gymnasium's `OffScreenViewer`, whose backend follows `MUJOCO_GL` when it is built,
    so the variable may be set after MuJoCo was imported) serves every camera: each call points its camera at
    a model camera by id. Close it with `close()` (or let it be collected).

    Args:
        model, data: the MuJoCo model and data; frames show the current `data`.
        cameras: model camera names, rendered in this order.
        size: image height and width in pixels.
        fast: turn multisampling, shadows and reflections off (about 10 -> 150 fps at 128 px on the CPU).
        upside_down: cameras whose raw images are upside down; they are turned by 180 degrees.
        label: the simulator's name, for error messages.
    """

    def __init__(self, model, data, cameras: list[str], size: int, fast: bool = True,
                 upside_down: Iterable[str] = (), label: str = "MuJoCo") -> None:
        self._viewer = None
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco
        from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct camera names, got {cameras}")
        if not 8 <= size <= 2048:
            raise ValueError(f"image size must be in [8, 2048] pixels, got {size}")
        known = model_camera_names(model)
        unknown = [c for c in cameras if c not in known]
        if unknown:
            raise ValueError(f"unknown {label} camera(s) {unknown}, expected some of {known}")
        # The offscreen buffer must hold the image; MuJoCo reads the multisample count and shadow-map size
        # when the render context is made, so all are set before the viewer (and its context) exists.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        if fast:
            model.vis.quality.offsamples = 0
            model.vis.quality.shadowsize = 0  # no shadow-map texture: halves the context's memory (~130 MB)
        self.model, self.data = model, data
        self.cameras = list(cameras)
        self.size = size
        self.upside_down = frozenset(upside_down)
        self._ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cameras]
        preload_triton()
        try:
            self._viewer = OffScreenViewer(model, data, size, size)
        except Exception as e:  # EGL/OSMesa missing or unusable: say what to do instead of a deep GL trace
            raise RenderError(
                f"offscreen rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')} failed "
                f"({type(e).__name__}: {e}); install EGL (apt-get install libegl1) or set MUJOCO_GL=osmesa"
            ) from e
        global _atexit_hooked
        if not _atexit_hooked:
            # Registered after mujoco.egl registered eglTerminate with the first context, so it runs before it
            # (atexit is last-in first-out) and live contexts are freed while EGL is still up.
            atexit.register(_close_live_renderers)
            _atexit_hooked = True
        _LIVE_RENDERERS.add(self)
        if fast:
            self._viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def upright(self, camera: str, image: np.ndarray) -> np.ndarray:
        """`image` [h,w,3] of `camera` as it should be seen: upside-down cameras turned by 180 degrees."""
        return image[::-1, ::-1] if camera in self.upside_down else image

    def render(self, upright_corners: bool = True) -> dict[str, np.ndarray]:
        """camera -> uint8 [size, size, 3] of the current state (raw buffer orientation if not upright)."""
        if self._viewer is None:
            raise RuntimeError("CameraRenderer is closed")
        self._viewer.make_context_current()  # several renderers may live in one process
        out = {}
        for cam, cam_id in zip(self.cameras, self._ids):
            image = self._viewer.render("rgb_array", camera_id=cam_id)  # already flipped from GL's bottom-up
            out[cam] = np.ascontiguousarray(self.upright(cam, image) if upright_corners else image)
        return out

    def close(self) -> None:
        """Free the OpenGL context (idempotent)."""
        if self._viewer is not None:
            self._viewer.make_context_current()
            self._viewer.con.free()
            self._viewer.free()
            self._viewer = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown may have torn down EGL already
            pass
