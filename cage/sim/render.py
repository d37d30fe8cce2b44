"""Headless rendering: the OpenGL backend, and an offscreen renderer that reads RGB and depth in one pass.

``cage.sim`` calls `select_gl_backend` on import. A ``MUJOCO_GL`` the user set is kept; otherwise EGL is
used when an EGL vendor library is installed, else OSMesa. The renderer opens its context with the
backend ``MUJOCO_GL`` names, even where `mujoco` was imported before (and chose a windowed default).
Shadows and reflections are off: they dominate the cost of software rendering.
"""

from __future__ import annotations

import ctypes.util
import os

import numpy as np

RENDER_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 (EGL) or libosmesa6 (MUJOCO_GL=osmesa)"


def select_gl_backend() -> str:
    """Set ``MUJOCO_GL`` (and nothing else) if the user has not; returns the backend in effect."""
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    has_egl = ctypes.util.find_library("EGL") and (
        ctypes.util.find_library("EGL_mesa") or ctypes.util.find_library("EGL_nvidia")
    )
    backend = "egl" if has_egl or not ctypes.util.find_library("OSMesa") else "osmesa"
    os.environ["MUJOCO_GL"] = backend
    return backend


def _gl_context_class() -> type:
    backend = os.environ.get("MUJOCO_GL", "").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:  # glfw (needs a display) or a platform default
        from mujoco import GLContext
    return GLContext


class OffscreenRenderer:
    """Renders cameras of one model into square RGB images (and metric depth) without a display.

    Args:
        model: the compiled model (its offscreen buffer must be at least ``size`` pixels wide and high).
        size: image side in pixels.
    """

    def __init__(self, model, size: int) -> None:
        import mujoco

        self._mujoco, self._model, self.size = mujoco, model, size
        self._gl = None
        try:
            self._gl = _gl_context_class()(size, size)
            self._gl.make_current()
        except Exception as exc:  # the backends raise ImportError, RuntimeError or their own errors
            raise RuntimeError(
                f"cannot create an offscreen OpenGL context with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                f"({exc}); install {RENDER_PACKAGES}"
            ) from exc
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, size, size)
        extent = model.stat.extent
        self._near, self._far = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def render(self, data, camera: int, depth: bool = False):
        """Render camera id ``camera``.

        Returns:
            uint8 (S, S, 3) RGB, and with ``depth`` also float32 (S, S) depth along the optical axis (m).
        """
        if self._context is None:
            raise RuntimeError("OffscreenRenderer.render called after close()")
        mujoco = self._mujoco
        self._gl.make_current()
        self._camera.fixedcamid = camera
        mujoco.mjv_updateScene(
            self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        rgb = np.empty((self.size, self.size, 3), dtype=np.uint8)
        buffer = np.empty((self.size, self.size), dtype=np.float32) if depth else None
        mujoco.mjr_readPixels(rgb, buffer, self._rect, self._context)
        rgb = np.flipud(rgb)  # OpenGL rows run bottom-up
        if not depth:
            return rgb
        # Reversed-z buffer (1 at the near plane, 0 at the far plane) -> distance along the optical axis.
        near, far = self._near, self._far
        metres = near * far / (buffer.astype(np.float64) * (far - near) + near)
        return rgb, np.flipud(metres).astype(np.float32)

    def close(self) -> None:
        """Free the OpenGL context and MuJoCo's render context (idempotent)."""
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL library may already be gone
            pass
