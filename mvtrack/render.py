"""Region (part-label) and depth images of the body model (the paper's section 2.4).

:class:`Renderer` renders, for one rig camera and a pose ``T_world_part``, the
region image (``0`` background, ``j + 1`` for part ``j`` in body order, uint8)
and the depth image (z along the camera's optical axis in metres, ``0`` for
background, float32), both ``(H, W)``. Pinhole model from ``K`` only:
distortion is ignored (the tracker works on undistorted views).

Backends (``backend=``):

- ``"numba"``: the z-buffer rasteriser of :mod:`mvtrack.raster` (CPU default).
- ``"pyrender"``: pyrender off-screen, SEG mode (exact labels, depth from the
  depth buffer), the reference and the GPU path. The GL platform is EGL (an
  NVIDIA GPU, or Mesa's llvmpipe on CPU machines) with OSMesa as fallback, or
  the one named by the environment variable ``MVTRACK_GL`` (``egl`` | ``osmesa``).
- ``"egl"``, ``"osmesa"``: pyrender on that GL platform.
- ``"auto"``: the environment variable ``MVTRACK_RENDER`` if set (any of the
  above), else ``"numba"``.

:attr:`Renderer.backend` names the backend in use (``numba``, ``egl`` or
``osmesa``); the choice is logged.

pyrender specifics (measured on Debian 12 / Mesa 22.3.6, see issue 3):

- One off-screen context per process, created on first use and kept for the
  life of the process (deleting an ``OffscreenRenderer`` under EGL breaks the
  others). Each :class:`Renderer` uploads its meshes once and moves them by
  node poses; one ``IntrinsicsCamera`` node per rig camera. Two renderers used
  alternately in one process share the context; pyrender then re-uploads the
  meshes of the scene being drawn (correct, slower).
- PyOpenGL reads ``PYOPENGL_PLATFORM`` when it is first imported, so pyrender is
  imported inside functions only, after the platform is set; a process uses
  one GL platform (falling back from EGL to OSMesa purges the half-imported
  modules first).
- The OpenCV -> OpenGL crossing is :func:`gl_camera_pose` (axes) and
  :func:`gl_intrinsics` (pixel centres at +0.5).
- With OSMesa, pyrender's shader cache is keyed on a context handle that
  PyOpenGL returns as a new ctypes object at every call, so every draw
  recompiled its shaders and leaked memory; :func:`_patch_osmesa_context_key`
  turns the handle into its integer address.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
from typing import Sequence

import numpy as np

from . import raster
from .errors import RenderError

log = logging.getLogger(__name__)

BACKENDS = ("auto", "numba", "pyrender", "egl", "osmesa")
GL_PLATFORMS = ("egl", "osmesa")
#: Environment variable choosing the backend that ``backend="auto"`` means.
ENV_BACKEND = "MVTRACK_RENDER"
#: Environment variable forcing the GL platform of the pyrender path.
ENV_GL = "MVTRACK_GL"
#: Near plane (m) of every backend: geometry closer to the camera is clipped.
NEAR = raster.DEFAULT_NEAR
#: Far plane of the pyrender path (m); pyrender needs one, numba has none.
FAR = 1000.0
#: |K[0, 1]| above this is a skewed camera, which pyrender cannot model.
MAX_SKEW = 1e-9
#: OpenCV camera axes (x right, y down, z forward) -> OpenGL (x right, y up, z back).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


# ---------------------------------------------------------------------------
# the OpenCV -> OpenGL crossing (the only place it happens)


def gl_camera_pose(T_world_cam: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV camera pose -> (4, 4) pose of the OpenGL (pyrender) camera.

    OpenGL cameras look along their -z with y up: ``T_world_cam @ diag(1, -1, -1, 1)``.
    """
    return np.asarray(T_world_cam, float) @ CV_TO_GL


def gl_intrinsics(K: np.ndarray) -> tuple[float, float, float, float]:
    """(3, 3) OpenCV K -> ``(fx, fy, cx, cy)`` for pyrender's ``IntrinsicsCamera``.

    OpenGL puts pixel centres at ``+0.5`` (OpenCV at integers), so the principal
    point moves by half a pixel; without it renders are 0.5 px off.
    """
    K = np.asarray(K, float)
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5


# ---------------------------------------------------------------------------
# the process-wide GL context


class _GLContext:
    """One pyrender ``OffscreenRenderer`` for the whole process."""

    def __init__(self, platform: str, offscreen, gl_renderer: str):
        self.platform = platform
        self.offscreen = offscreen
        self.gl_renderer = gl_renderer
        self.lock = threading.Lock()


_CONTEXT: _GLContext | None = None
_CONTEXT_LOCK = threading.Lock()
#: Messages of GL platforms that failed in this process.
_FAILED: dict[str, str] = {}


def _purge_gl_modules() -> None:
    """Forget PyOpenGL and pyrender so that they can be imported for another platform."""
    for name in list(sys.modules):
        if name in ("OpenGL", "pyrender") or name.startswith(("OpenGL.", "pyrender.")):
            del sys.modules[name]


def _patch_osmesa_context_key() -> None:
    """Make PyOpenGL's context id under OSMesa a stable integer.

    ``OSMesaGetCurrentContext`` returns a fresh ctypes pointer object at every
    call; pyrender's ``ShaderProgramCache`` and PyOpenGL's per-context storage
    key on it, so each draw compiled its shaders again and stored more data
    (about 5x slower, ~5 MB per render). Keying on the address fixes both.
    """
    import ctypes

    import OpenGL.contextdata as cd

    if getattr(cd.getContext, "_mvtrack_patched", False):
        return
    original = cd.getContext

    def getContext(context=None):  # noqa: N802 (PyOpenGL's name)
        ctx = original(context)
        if isinstance(ctx, int):
            return ctx
        return ctypes.cast(ctx, ctypes.c_void_p).value or 0

    getContext._mvtrack_patched = True
    cd.getContext = getContext


def _fit_osmesa_viewport(offscreen, width: int, height: int) -> None:
    """Resize an OSMesa context's default framebuffer in place.

    pyrender treats OSMesa as unable to resize and destroys and re-creates the
    whole context (shaders, meshes) whenever the viewport size changes, e.g.
    at every switch between cameras of different sizes. OSMesa itself takes a
    new size at ``OSMesaMakeCurrent`` as long as the buffer is large enough, so
    grow the buffer if needed and give the platform the new size.
    """
    plat = offscreen._platform
    if (plat.viewport_width, plat.viewport_height) == (width, height):
        return
    from OpenGL import arrays

    if plat._buffer is None or plat._buffer.size < width * height * 4:
        plat._buffer = arrays.GLubyteArray.zeros((height, width, 4))
    plat.viewport_width, plat.viewport_height = width, height


def _import_pyrender(platform: str):
    """Import pyrender for ``platform`` (the environment must already name it)."""
    # numpy 2 removed np.infty, which pyrender 0.1.45 still uses (mesh bounds,
    # shadows); restore the alias only where it is missing.
    if not hasattr(np, "infty"):
        np.infty = np.inf
    import pyrender

    if platform == "osmesa":
        _patch_osmesa_context_key()
    return pyrender


def _create_context(platform: str) -> _GLContext:
    current = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL.platform" in sys.modules and current != platform:
        _purge_gl_modules()
    os.environ["PYOPENGL_PLATFORM"] = platform
    try:
        pyrender = _import_pyrender(platform)
        offscreen = pyrender.OffscreenRenderer(64, 64)
        from OpenGL.GL import GL_RENDERER, GL_VERSION, glGetString

        offscreen._platform.make_current()
        name = f"{glGetString(GL_RENDERER).decode()} / {glGetString(GL_VERSION).decode()}"
        offscreen._platform.make_uncurrent()
    except Exception as exc:  # PyOpenGL/pyrender raise many kinds
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0] if str(exc) else type(exc).__name__
        _FAILED[platform] = msg
        _purge_gl_modules()
        if current is None:
            os.environ.pop("PYOPENGL_PLATFORM", None)
        else:
            os.environ["PYOPENGL_PLATFORM"] = current
        raise RenderError(f"pyrender {platform} backend unavailable: {msg}") from None
    return _GLContext(platform, offscreen, name)


def gl_context(platform: str | None = None) -> _GLContext:
    """The process's GL context, created on first call.

    ``platform``: ``"egl"``, ``"osmesa"``, or ``None`` for ``$MVTRACK_GL`` if
    set, else EGL then OSMesa. Raises :class:`RenderError` if none works, or if
    the process already uses another platform.
    """
    global _CONTEXT
    if platform is None:
        env = os.environ.get(ENV_GL, "").strip().lower()
        if env and env not in GL_PLATFORMS:
            raise RenderError(f"{ENV_GL}={env!r}: expected one of {', '.join(GL_PLATFORMS)}")
        platform = env or None
    elif platform not in GL_PLATFORMS:
        raise RenderError(f"unknown GL platform {platform!r}: expected one of {', '.join(GL_PLATFORMS)}")
    if sys.flags.optimize:
        # pyrender makes GL calls inside assert statements, which -O strips
        raise RenderError("pyrender backends do not work under python -O (use the numba backend)")
    with _CONTEXT_LOCK:
        if _CONTEXT is not None:
            if platform is not None and platform != _CONTEXT.platform:
                raise RenderError(f"cannot use pyrender {platform}: this process already renders "
                                  f"with {_CONTEXT.platform} (one GL platform per process)")
            return _CONTEXT
        candidates = [platform] if platform else list(GL_PLATFORMS)
        errors = []
        for cand in candidates:
            if cand in _FAILED:
                errors.append(f"{cand}: {_FAILED[cand]}")
                continue
            try:
                _CONTEXT = _create_context(cand)
            except RenderError:
                errors.append(f"{cand}: {_FAILED[cand]}")
                log.debug("GL platform %s failed: %s", cand, _FAILED[cand])
                continue
            log.info("render: pyrender on %s (%s)", cand, _CONTEXT.gl_renderer)
            return _CONTEXT
        raise RenderError("no off-screen rendering backend works (" + "; ".join(errors) + ")")


def set_viewport(ctx: _GLContext, size: tuple[int, int]) -> None:
    """Make the next render of ``ctx`` (from :func:`gl_context`) ``size = (w, h)`` pixels.

    Sets the off-screen renderer's viewport; under OSMesa also resizes its
    buffer in place (:func:`_fit_osmesa_viewport`). Call with ``ctx.lock`` held.
    """
    off = ctx.offscreen
    off.viewport_width, off.viewport_height = int(size[0]), int(size[1])
    if ctx.platform == "osmesa":
        _fit_osmesa_viewport(off, int(size[0]), int(size[1]))


# ---------------------------------------------------------------------------
# the renderer


def resolve_backend(backend: str) -> str:
    """The backend ``backend`` stands for: ``"numba"``, ``"pyrender"``, ``"egl"`` or
    ``"osmesa"`` (``"auto"`` resolved through ``$MVTRACK_RENDER``); raises
    :class:`RenderError` for an unknown name."""
    return _resolve_backend(backend)


def _resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise RenderError(f"unknown render backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if backend == "auto":
        env = os.environ.get(ENV_BACKEND, "").strip().lower()
        if env:
            if env not in BACKENDS or env == "auto":
                raise RenderError(f"{ENV_BACKEND}={env!r}: expected one of {', '.join(BACKENDS[1:])}")
            return env
        return "numba"
    return backend


def _meshes_are_closed(body) -> bool:
    """True if every part mesh is a closed, outward-oriented volume (back faces may be culled).

    trimesh's ``is_volume`` of every part, kept in the mesh cache (:func:`mvtrack.body.cache_key`)
    under a hash of the meshes' arrays, so that a warm start does not import trimesh (0.6 s)."""
    import hashlib

    from .body import cache_key, cache_read, cache_write

    h = hashlib.sha256()
    for p in body.parts:
        for a in (np.ascontiguousarray(p.vertices, np.float64), np.ascontiguousarray(p.faces, np.int64)):
            h.update(repr(a.shape).encode())
            h.update(a.tobytes())
    key = cache_key("meshes-closed", h.hexdigest())
    name = None if key is None else f"closed-{key}"
    hit = None if name is None else cache_read(name)
    if hit in (b"0", b"1"):
        return hit == b"1"
    import trimesh

    closed = all(trimesh.Trimesh(p.vertices, p.faces, process=False).is_volume for p in body.parts)
    if name is not None:
        cache_write(name, b"1" if closed else b"0")
    return closed


class Renderer:
    """Region and depth images of ``body`` seen by ``cameras``.

    Args:
        body: the :class:`mvtrack.body.Body` (at most 255 parts).
        cameras: sequence of :class:`mvtrack.camera.Camera` (rig order).
        backend: ``"auto"`` | ``"numba"`` | ``"pyrender"`` | ``"egl"`` | ``"osmesa"``.
        cull_back: skip back faces; ``None`` culls when every part mesh is a
            closed outward-oriented volume (then the images are the same).
        near: near clipping plane (m).
    """

    def __init__(self, body, cameras: Sequence, backend: str = "auto", *,
                 cull_back: bool | None = None, near: float = NEAR):
        self.body = body
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise RenderError("no cameras to render")
        if len(body.parts) > 255:
            raise RenderError(f"at most 255 body parts fit uint8 labels, got {len(body.parts)}")
        self.near = float(near)
        self.cull_back = _meshes_are_closed(body) if cull_back is None else bool(cull_back)
        self._K = [np.ascontiguousarray(np.asarray(c.K, np.float64)) for c in self.cameras]
        self._T_cam_world = np.stack([c.T_cam_world for c in self.cameras])
        chosen = _resolve_backend(backend)
        if chosen == "numba":
            self.backend = "numba"
            self._packed = raster.pack_meshes([(p.vertices, p.faces) for p in body.parts])
        else:
            for c in self.cameras:
                if abs(float(c.K[0, 1])) > MAX_SKEW:
                    raise RenderError(f"camera {c.name}: pyrender cannot model a skewed K (K[0,1]="
                                      f"{float(c.K[0, 1])})")
            ctx = gl_context(None if chosen == "pyrender" else chosen)
            self.backend = ctx.platform
            self._ctx = ctx
            self._build_scene()
        log.info("render: backend %s, %d cameras, %d triangles, cull_back=%s",
                 self.backend, len(self.cameras), body.n_triangles, self.cull_back)

    # ---- pyrender scene ------------------------------------------------------------
    def _build_scene(self) -> None:
        import pyrender

        scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(1.0, 1.0, 1.0))
        self._part_nodes = []
        self._seg_map = {}
        for j, part in enumerate(self.body.parts):
            material = pyrender.MetallicRoughnessMaterial(doubleSided=not self.cull_back)
            prim = pyrender.Primitive(positions=np.asarray(part.vertices, np.float32),
                                      indices=np.asarray(part.faces, np.uint32), material=material)
            node = scene.add(pyrender.Mesh([prim], name=part.name), name=part.name)
            self._part_nodes.append(node)
            self._seg_map[node] = (j + 1, 0, 0)
        self._cam_nodes = []
        for c in self.cameras:
            fx, fy, cx, cy = gl_intrinsics(c.K)
            cam = pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=self.near, zfar=FAR)
            self._cam_nodes.append(scene.add(cam, pose=gl_camera_pose(c.T_world_cam), name=c.name))
        self._scene = scene

    def _gl_set_pose(self, T_world_part: np.ndarray) -> None:
        for node, T in zip(self._part_nodes, T_world_part):
            self._scene.set_pose(node, T)

    def _gl_render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        import pyrender

        cam = self.cameras[i]
        self._scene.main_camera_node = self._cam_nodes[i]
        off = self._ctx.offscreen
        off.viewport_width, off.viewport_height = cam.size
        if self._ctx.platform == "osmesa":
            _fit_osmesa_viewport(off, *cam.size)
        color, depth = off.render(self._scene, pyrender.RenderFlags.SEG, seg_node_map=self._seg_map)
        return np.ascontiguousarray(color[..., 0]), np.asarray(depth, np.float32)

    # ---- public ----------------------------------------------------------------------
    def _check_pose(self, T_world_part) -> np.ndarray:
        T = np.asarray(T_world_part, np.float64)
        P = len(self.body.parts)
        if T.shape != (P, 4, 4):
            raise ValueError(f"T_world_part: expected shape ({P}, 4, 4), got {T.shape}")
        return T

    def render(self, T_world_part: np.ndarray, cam_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Render one view.

        Args:
            T_world_part: (P, 4, 4) pose of every part (body order).
            cam_index: index of the camera in ``cameras``.

        Returns:
            labels (H, W) uint8 (0 background, j+1 part j) and depth (H, W)
            float32 (z in metres, 0 background); new arrays.
        """
        T = self._check_pose(T_world_part)
        i = int(cam_index)
        if not 0 <= i < len(self.cameras):
            raise IndexError(f"cam_index {cam_index} out of range for {len(self.cameras)} cameras")
        if self.backend == "numba":
            return self._numba_render(T, i)
        with self._ctx.lock:
            self._gl_set_pose(T)
            return self._gl_render(i)

    def render_all(self, T_world_part: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Render every camera: list of (labels (H, W) uint8, depth (H, W) float32) in camera order."""
        T = self._check_pose(T_world_part)
        if self.backend == "numba":
            return [self._numba_render(T, i) for i in range(len(self.cameras))]
        with self._ctx.lock:
            self._gl_set_pose(T)
            return [self._gl_render(i) for i in range(len(self.cameras))]

    def _numba_render(self, T: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        cam = self.cameras[i]
        v, vp, f, fl = self._packed
        T_cam_part = np.ascontiguousarray(self._T_cam_world[i] @ T)
        return raster.render_view(v, vp, f, fl, T_cam_part, self._K[i], cam.width, cam.height,
                                  self.near, self.cull_back)
