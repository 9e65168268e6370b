"""Offscreen rendering of the robot's cameras and their person segmentation in one GPU read-back.

On Mesa's software rasteriser the cost of a render is mostly per call and per read-back (REFERENCE.md
section 9), so every view is drawn into its own viewport of one offscreen framebuffer, side by side, and
the segmentation views into the viewports after them; one `mjr_readPixels` fetches them all. This is about
30% faster than a `mujoco.Renderer` call per view.

Set MUJOCO_GL=egl (the package does so on import unless it is already set) before mujoco is first imported.
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen on a headless machine; must precede the mujoco import
import mujoco  # noqa: E402

_OBJ_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing arrays with the pybind enum is slow


class ViewRenderer:
    """Draws `cameras` (MuJoCo camera ids) at `size` x `size` pixels; owns its GL context."""

    def __init__(self, model: mujoco.MjModel, size: int, cameras: list[int], geom_person: np.ndarray):
        self.model, self.size, self.cameras = model, size, list(cameras)
        width = size * 2 * len(cameras)  # every view, in colour and in segmentation
        if model.vis.global_.offwidth < width or model.vis.global_.offheight < size:
            raise ValueError(
                f"model offscreen buffer is {model.vis.global_.offwidth}x{model.vis.global_.offheight} px; "
                f"{len(cameras)} views in colour and segmentation at {size} px need {width}x{size}"
            )
        try:
            self._gl = mujoco.GLContext(width, size)
            self._gl.make_current()
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except (mujoco.FatalError, RuntimeError) as exc:
            raise RuntimeError(
                f"cannot open an offscreen OpenGL context ({exc}); MUJOCO_GL is {os.environ.get('MUJOCO_GL')!r}: "
                "set MUJOCO_GL=egl (Mesa) or osmesa before anything imports mujoco"
            ) from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._geom_person = geom_person  # int32 [ngeom + 1], person index per geom id, -1 otherwise
        self._buffer = np.empty(size * width * 3, dtype=np.uint8)  # flat: a read of fewer viewports stays contiguous
        self._closed = False

    def render(
        self, data: mujoco.MjData, rgb: bool, seg_views: tuple[int, ...] = ()
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(frames uint8 [v, h, w, 3] or None, person index int32 [len(seg_views), h, w] or None).

        Person index: 0 for the target, k for person k, -1 where no person is seen."""
        if self._closed:
            raise RuntimeError("render called after close()")
        self._gl.make_current()
        s, n = self.size, len(self.cameras)
        flags = self._scene.flags
        views = list(range(n)) if rgb else []
        for slot, v in enumerate(views):
            self._draw(data, self.cameras[v], slot, segment=False)
        for slot, v in enumerate(seg_views, start=len(views)):
            self._draw(data, self.cameras[v], slot, segment=True)
        used = len(views) + len(seg_views)
        if used == 0:
            return None, None
        out = self._buffer[: s * used * s * 3].reshape(s, used * s, 3)
        mujoco.mjr_readPixels(out, None, mujoco.MjrRect(0, 0, used * s, s), self._ctx)
        out = out[::-1]  # OpenGL rows run bottom-up
        frames = np.stack([out[:, k * s : (k + 1) * s] for k in range(len(views))]) if views else None
        seg = None
        if seg_views:
            seg = np.stack([self._decode(out[:, k * s : (k + 1) * s]) for k in range(len(views), used)])
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        return frames, seg

    def _draw(self, data: mujoco.MjData, camera: int, slot: int, segment: bool) -> None:
        self._cam.fixedcamid = camera
        mujoco.mjv_updateScene(
            self.model, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segment
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segment
        mujoco.mjr_render(mujoco.MjrRect(slot * self.size, 0, self.size, self.size), self._scene, self._ctx)

    def _decode(self, rgb: np.ndarray) -> np.ndarray:
        """Segmentation colours -> person index. Colour = scene geom's segid + 1 (0 is background)."""
        segid = (
            rgb[..., 0].astype(np.int32) | (rgb[..., 1].astype(np.int32) << 8) | (rgb[..., 2].astype(np.int32) << 16)
        )
        n = self._scene.ngeom
        table = np.full(n + 1, -1, dtype=np.int32)
        for g in self._scene.geoms[:n]:
            if g.segid >= 0 and g.objtype == _OBJ_GEOM and 0 <= g.objid:
                table[g.segid + 1] = self._geom_person[g.objid]
        return table[np.clip(segid, 0, n)]

    def close(self) -> None:
        if not self._closed:
            self._ctx.free()
            self._gl.free()
            self._closed = True
