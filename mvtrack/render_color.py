"""Textured colour images of the body in a textured scene, through pyrender.

The GL counterpart of the simulator's numpy colour path
(:meth:`mvtrack.simulate.Scene.shade`: labels + depth, back-projection,
solid textures evaluated per pixel). :class:`ColorRenderer` draws the same
scene with pyrender off-screen:

- **Parts**: each part is a textured mesh. Its texture image is an *atlas*
  (:func:`build_atlas`): every triangle is laid flat, true to scale, in a
  rectangle of texels (alone, or unfolded with the neighbour across its
  longest edge) with a gutter of :data:`ATLAS_MARGIN` texels, and each texel
  holds the part's solid texture evaluated at the texel's point on the
  triangle's plane (gutter texels: the plane just beyond the edge, so
  bilinear filtering at an edge, and multisampled pixels shaded at a centre
  outside the triangle, read the continued pattern, not a neighbour's).
  Texel size: the nominal pixel footprint (m per pixel at the subject) over
  :data:`TEXELS_PER_PIXEL`; the solid textures are baked with that
  footprint, so their own anti-aliasing fade (:func:`textures.fade`) is the
  one the numpy path applies at that distance. The atlas is sampled
  bilinearly without mipmaps (coarse mip levels would blend neighbouring
  charts' rectangles).
- **Background**: flat textured rectangles (:class:`TexturedQuad`, e.g. the
  room as a textured box, :func:`room_quads`), drawn unlit (``FLAT``, their
  texture is the final colour, static shading baked in) and mipmapped, once
  per camera when the renderer is built (at :data:`BACKGROUND_SUPERSAMPLE`
  times the size, averaged down); the background never moves, so each
  frame composites the body over the cached view. Without quads the
  background is one colour.
- **Body pose**: meshes and textures are uploaded once; each frame moves the
  part nodes (``T_world_part``). The GL context, the OpenCV -> OpenGL camera
  crossing and the OSMesa viewport handling are :mod:`mvtrack.render`'s
  (:func:`~mvtrack.render.gl_context`, :func:`~mvtrack.render.gl_camera_pose`,
  :func:`~mvtrack.render.gl_intrinsics`, :func:`~mvtrack.render.set_viewport`).
  Renderers drawn alternately share that one context, and pyrender then
  re-uploads the meshes and textures of the scene being drawn (correct,
  slower): the simulator takes its region images from this renderer's scene
  (:meth:`ColorRenderer.render_labels`) rather than from a second pyrender
  :class:`~mvtrack.render.Renderer`.

Shading (``shading=``):

- ``"flat"``: albedo only, pyrender's ``FLAT`` mode: the output is the
  texture sample itself (exact up to 8-bit texture storage).
- ``"lambert"``: the simulator's model ``albedo * (AMBIENT + DIFFUSE *
  max(n . l, 0))`` (:func:`mvtrack.textures.lambert`). The part normals turn
  with the pose, so shading cannot be baked into the textures; it is
  pyrender's lit pass with the scene's ambient light :data:`AMBIENT` and one
  directional light along :data:`LIGHT_DIR` of intensity
  :data:`LIGHT_INTENSITY`, a material of roughness 1 and metallic 0. pyrender
  decodes base-colour textures from sRGB and writes ``colour ** (1 / 2.2)``,
  so textures are stored sRGB-encoded and the output is raised to 2.2:
  the ambient term is then exact, the diffuse term is lambert's times
  ``(1 - F) / (1 - F0)`` with pyrender's Fresnel ``F`` (``F0 = 0.04``; within
  2 % for the views of a ring rig) and pyrender adds a grey specular term of
  at most about ``0.04 * LIGHT_INTENSITY / (2 pi) ~ 0.01`` (one to three
  grey levels, a little more at grazing view). Normals: the part meshes'
  smooth vertex normals, interpolated per pixel (the numpy path blends the
  nearest vertices' normals).

Output of :meth:`ColorRenderer.render`: ``(H, W, 3)`` float32 BGR in
``[0, 1]``, the simulator's colour format (:func:`mvtrack.simulate.to_uint8`
makes the video frame). Anti-aliasing: under EGL pyrender multisamples
colour (4x) in every mode but ``SEG``, so pixels on silhouettes and texture
edges of the geometry blend the colours on both sides (the numpy path
samples each pixel centre once); the body is drawn over a transparent
background and composited with the multisampled coverage (alpha), in linear
colour. OSMesa does not multisample (pyrender draws into its single-sample
RGB default framebuffer; coverage then comes from the depth buffer). Region
images of the same scene come from :meth:`ColorRenderer.render_labels`
(``SEG`` mode: exact labels).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from . import textures as tex
from .errors import RenderError
from .render import FAR, MAX_SKEW, NEAR, gl_camera_pose, gl_context, gl_intrinsics, set_viewport

log = logging.getLogger(__name__)

SHADINGS = ("lambert", "flat")
#: Atlas texels per image pixel at the nominal footprint (texel = footprint /
#: this): finer than the pixel grid so that bilinear reconstruction keeps the
#: pattern contrast the numpy path point-samples (measured in
#: tests/test_render_color.py).
TEXELS_PER_PIXEL = 2.5
#: Gutter (texels) around each triangle in the atlas. Bilinear filtering reads
#: texel centres up to one texel beyond a sample point, and under
#: multisampling a pixel that a triangle covers only in part is shaded at the
#: pixel centre, which may lie MSAA_REACH_PX beyond the triangle's edge (4x
#: rotated grid: a covered sample is within 0.4 px of the centre); the gutter
#: holds for views up to FOOTPRINT_RANGE times the nominal footprint.
MSAA_REACH_PX = 0.5
FOOTPRINT_RANGE = 2.0
ATLAS_MARGIN = 1 + int(np.ceil(MSAA_REACH_PX * TEXELS_PER_PIXEL * FOOTPRINT_RANGE))


def atlas_margin(footprint: float, texel: float) -> int:
    """Gutter texels for atlases of ``texel`` (m) seen at ``footprint`` (m per pixel)."""
    return 1 + int(np.ceil(MSAA_REACH_PX * footprint / texel * FOOTPRINT_RANGE - 1e-9))
#: Largest atlas side (texels); llvmpipe and current GPUs take 16384.
MAX_ATLAS_SIDE = 8192
#: Subject distance (m) for the nominal footprint when the cameras do not
#: surround a point (fewer than 2 cameras).
DEFAULT_SUBJECT_DISTANCE = 4.0
#: pyrender's lit shader: sRGB-decoded base colour, output ``** (1 / GAMMA)``.
GAMMA = 2.2
#: pyrender's dielectric Fresnel F0 and the ``(1 - 0.04)`` factor of its diffuse colour.
PYRENDER_F0 = 0.04
#: The simulator's lambert model (``mvtrack.textures``).
LIGHT_DIR = tuple(np.asarray(tex.LIGHT_DIR, float) / np.linalg.norm(tex.LIGHT_DIR))
AMBIENT = tex.AMBIENT
#: Directional light intensity giving ``DIFFUSE * n . l`` through pyrender's
#: BRDF at Fresnel F0: diffuse ``= n.l * I * (1 - F0) * (1 - F0) * albedo / pi``.
LIGHT_INTENSITY = tex.DIFFUSE * np.pi / (1.0 - PYRENDER_F0) ** 2
#: The background is drawn once per camera at this many times the view's size
#: and averaged down (box filter): mipmaps alone blur floors seen at grazing
#: angles (they are isotropic).
BACKGROUND_SUPERSAMPLE = 2
#: Texture evaluations per chunk while baking (memory bound).
BAKE_CHUNK = 200_000
#: Room bake: texel (m) = max(this many nominal footprints, the size that keeps
#: the room within ROOM_MAX_TEXELS; Room.colors costs ~1.6 us a texel on one core).
ROOM_TEXELS_PER_FOOTPRINT = 1.0
ROOM_MAX_TEXELS = 2_000_000


# ---------------------------------------------------------------------------
# colour encodings


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (the inverse of pyrender's ``srgb_to_linear``)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(x, np.float64) * 255.0), 0, 255).astype(np.uint8)


def nominal_footprint(cameras: Sequence, point: np.ndarray | None = None) -> float:
    """Median metres per pixel at ``point`` (3,) over ``cameras``: ``distance / fx``.

    ``point`` None: the centroid of the camera centres (the middle of a ring
    rig), or :data:`DEFAULT_SUBJECT_DISTANCE` in front of a single camera.
    """
    centres = np.stack([np.asarray(c.t_world_cam, float) for c in cameras])
    fx = np.array([float(c.K[0, 0]) for c in cameras])
    if point is None:
        d = np.linalg.norm(centres - centres.mean(axis=0), axis=1)
        if len(cameras) < 2 or np.median(d) < 0.1:
            d = np.full(len(cameras), DEFAULT_SUBJECT_DISTANCE)
    else:
        d = np.linalg.norm(centres - np.asarray(point, float), axis=1)
    return float(np.median(d / fx))


# ---------------------------------------------------------------------------
# the part atlas


@dataclass(frozen=True)
class Atlas:
    """A triangle mesh with per-triangle texture coordinates into one image.

    ``positions``, ``normals`` (3F, 3) float32: the mesh with its vertices
    split per triangle (triangle ``k`` is vertices ``3k, 3k+1, 3k+2``), smooth
    vertex normals of the original mesh. ``uv`` (3F, 2) float32 GL texture
    coordinates (v up). ``size`` (w, h) of the image; ``texel_rows``,
    ``texel_cols`` (N,) the used texels and ``texel_points`` (N, 3) their
    points (mesh frame) where the texture is evaluated. ``texel`` (m).
    """

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    size: tuple[int, int]
    texel_rows: np.ndarray
    texel_cols: np.ndarray
    texel_points: np.ndarray
    texel: float


def build_atlas(vertices: np.ndarray, faces: np.ndarray, texel: float,
                margin: int = ATLAS_MARGIN) -> Atlas:
    """Lay every triangle of a mesh flat in a texture atlas, true to scale.

    Args:
        vertices: (V, 3) mesh vertices; faces: (F, 3) vertex indices.
        texel: texel size in metres (isometric: the same on every triangle).
        margin: gutter texels on each side of a chart's rectangle.

    Charts: two triangles whose longest edge is the same mesh edge (the two
    halves of a quad of a cylinder strip) are unfolded about it into one
    rectangle, every other triangle gets its own; the longest edge runs along
    the image's u axis, one apex on each side of it (image rows). Rectangles
    are packed in shelves (tallest first). A texel's point is the point of its
    triangle's plane (the one on its side of the edge) under the texel centre,
    inside the triangle or just beyond it. Raises :class:`RenderError` if the
    atlas would exceed :data:`MAX_ATLAS_SIDE`.
    """
    import trimesh

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if not texel > 0:
        raise RenderError(f"atlas texel size must be positive, got {texel}")
    normals_v = np.asarray(trimesh.Trimesh(V, F, process=False).vertex_normals, np.float64)
    tri = V[F]                                              # (F, 3, 3)
    # rotate each triangle's corners so that edge 0 -> 1 is its longest
    elen = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # edge k: corner k -> k+1
    start = np.argmax(elen, axis=1)
    order = (start[:, None] + np.arange(3)[None]) % 3
    Fr = np.take_along_axis(F, order, axis=1)
    a, b, c = (V[Fr[:, k]] for k in range(3))
    L = np.linalg.norm(b - a, axis=1)
    e_u = (b - a) / np.maximum(L, 1e-15)[:, None]
    w_c = c - a
    cu = np.sum(w_c * e_u, axis=1)
    perp = w_c - cu[:, None] * e_u
    cv = np.linalg.norm(perp, axis=1)
    # degenerate (zero-height) triangles: any direction perpendicular to the base
    any_perp = np.cross(e_u, np.where(np.abs(e_u[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    any_perp /= np.maximum(np.linalg.norm(any_perp, axis=1, keepdims=True), 1e-15)
    e_v = np.where(cv[:, None] > 1e-15, perp / np.maximum(cv, 1e-15)[:, None], any_perp)
    # charts: (upper triangle, lower triangle or -1); the lower one runs its edge b -> a
    partner = {}
    for k, (i0, i1) in enumerate(Fr[:, :2]):
        partner.setdefault((int(i0), int(i1)), k)
    charts, used = [], np.zeros(len(F), bool)
    for k, (i0, i1) in enumerate(Fr[:, :2]):
        if used[k]:
            continue
        m = partner.get((int(i1), int(i0)), -1)
        if m < 0 or used[m] or m == k:
            m = -1
        used[k] = True
        if m >= 0:
            used[m] = True
        charts.append((k, m))
    up = np.array([k for k, _ in charts])
    lo = np.array([m for _, m in charts])
    cv_lo = np.where(lo >= 0, cv[np.maximum(lo, 0)], 0.0)
    rw = np.ceil(L[up] / texel).astype(np.int64) + 2 * margin
    rh = np.ceil((cv[up] + cv_lo) / texel).astype(np.int64) + 2 * margin
    # shelf packing, tallest rectangles first
    total = float(np.sum(rw * rh))
    side = int(max(rw.max(), np.ceil(np.sqrt(total * 1.1))))
    x0 = np.zeros(len(charts), np.int64)
    y0 = np.zeros(len(charts), np.int64)
    x = y = shelf = 0
    for k in np.argsort(-rh, kind="stable"):
        if x + rw[k] > side:
            y += shelf
            x = shelf = 0
        x0[k], y0[k] = x, y
        x += rw[k]
        shelf = max(shelf, rh[k])
    height = int(y + shelf)
    if max(side, height) > MAX_ATLAS_SIDE:
        raise RenderError(f"texture atlas of {side}x{height} texels exceeds {MAX_ATLAS_SIDE} "
                          f"(texel {texel * 1e3:.2f} mm too fine for this mesh)")
    # vertex texture coordinates (image pixels, x right, y down; GL v = 1 - y / h) and texel points
    px = np.zeros((len(F), 3))
    py = np.zeros((len(F), 3))
    rows, cols, pts = [], [], []
    for n, (k, m) in enumerate(charts):
        xa = x0[n] + margin                       # the edge's start (vertex a of the upper triangle)
        ye = y0[n] + margin + cv_lo[n] / texel    # the edge's row
        px[k] = [xa, xa + L[k] / texel, xa + cu[k] / texel]
        py[k] = [ye, ye, ye + cv[k] / texel]
        jj, ii = np.meshgrid(np.arange(rw[n]), np.arange(rh[n]))
        jj, ii = jj.ravel(), ii.ravel()
        su = (x0[n] + jj + 0.5 - xa) * texel      # along the edge from a[k]
        sv = (y0[n] + ii + 0.5 - ye) * texel      # > 0: the upper triangle's side
        p = a[k] + su[:, None] * e_u[k] + sv[:, None] * e_v[k]
        if m >= 0:
            # the lower triangle's edge runs b[k] -> a[k]: its u is L - su, its v is -sv
            px[m] = [xa + L[k] / texel, xa, xa + (L[k] - cu[m]) / texel]
            py[m] = [ye, ye, ye - cv[m] / texel]
            below = sv < 0
            p[below] = a[m] + (L[k] - su[below, None]) * e_u[m] - sv[below, None] * e_v[m]
        rows.append(y0[n] + ii)
        cols.append(x0[n] + jj)
        pts.append(p)
    uv = np.stack([px / side, 1.0 - py / height], axis=2).reshape(-1, 2)
    return Atlas(positions=V[Fr].reshape(-1, 3).astype(np.float32),
                 normals=normals_v[Fr].reshape(-1, 3).astype(np.float32),
                 uv=uv.astype(np.float32), size=(side, height), texel_rows=np.concatenate(rows),
                 texel_cols=np.concatenate(cols), texel_points=np.concatenate(pts), texel=float(texel))


def bake(texture: Callable, points: np.ndarray, footprint: float | None) -> np.ndarray:
    """(N, 3) points -> (N, 3) BGR in [0, 1] of a solid texture, evaluated in chunks
    with a constant ``footprint`` (m per pixel; None: no fading)."""
    out = np.empty((len(points), 3))
    for s in range(0, len(points), BAKE_CHUNK):
        p = points[s:s + BAKE_CHUNK]
        fp = None if footprint is None else np.full(len(p), float(footprint))
        out[s:s + BAKE_CHUNK] = tex._call(texture, p, fp)
    return np.clip(out, 0.0, 1.0)


# ---------------------------------------------------------------------------
# the background


@dataclass(frozen=True)
class TexturedQuad:
    """A flat textured rectangle of the static background (world frame).

    Its points are ``corner + s * edge_u + t * edge_v`` for ``s, t`` in
    [0, 1]; ``image`` (h, w, 3) float BGR in [0, 1], its pixel (row i, column
    j) centred at ``s = (j + 0.5) / w, t = (i + 0.5) / h``. Drawn unlit,
    visible from both sides.
    """

    corner: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray
    image: np.ndarray

    def texel_points(self) -> np.ndarray:
        """(h, w, 3) world points of the image's pixel centres."""
        h, w = self.image.shape[:2]
        s = (np.arange(w) + 0.5) / w
        t = (np.arange(h) + 0.5) / h
        return (np.asarray(self.corner, float) + s[None, :, None] * np.asarray(self.edge_u, float)
                + t[:, None, None] * np.asarray(self.edge_v, float))


def room_quads(room: "tex.Room", texel: float, max_texels: int = ROOM_MAX_TEXELS) -> list[TexturedQuad]:
    """The six surfaces of a :class:`mvtrack.textures.Room` as textured quads.

    Each texel holds :meth:`Room.colors` seen from the room's centre (with the
    room's own static shading); no fading (the quads are mipmapped). The texel
    grows beyond ``texel`` (m) where the room would need more than
    ``max_texels`` texels.
    """
    hf, ht = float(room.half), float(room.height)
    area = 2 * (2 * hf) ** 2 + 4 * (2 * hf) * ht
    texel = max(float(texel), float(np.sqrt(area / max_texels)))
    C = np.array  # corners and edges of floor, ceiling, and the walls x = +-half, y = +-half
    faces = [(C([-hf, -hf, 0.0]), C([2 * hf, 0, 0]), C([0, 2 * hf, 0])),
             (C([-hf, -hf, ht]), C([2 * hf, 0, 0]), C([0, 2 * hf, 0])),
             (C([hf, -hf, 0.0]), C([0, 2 * hf, 0]), C([0, 0, ht])),
             (C([-hf, -hf, 0.0]), C([0, 2 * hf, 0]), C([0, 0, ht])),
             (C([-hf, hf, 0.0]), C([2 * hf, 0, 0]), C([0, 0, ht])),
             (C([-hf, -hf, 0.0]), C([2 * hf, 0, 0]), C([0, 0, ht]))]
    origin = np.array([0.0, 0.0, ht / 2])
    out = []
    for corner, eu, ev in faces:
        w = max(2, int(np.ceil(np.linalg.norm(eu) / texel)))
        h = max(2, int(np.ceil(np.linalg.norm(ev) / texel)))
        q = TexturedQuad(corner, eu, ev, np.zeros((h, w, 3)))
        p = q.texel_points().reshape(-1, 3)
        # pull the texel points a hair inside so that the ray's first hit is this face
        inward = origin - p
        col = np.empty((len(p), 3))
        for s in range(0, len(p), BAKE_CHUNK):
            d = (p[s:s + BAKE_CHUNK] + 1e-6 * inward[s:s + BAKE_CHUNK]) - origin
            col[s:s + BAKE_CHUNK] = room.colors(origin, d)
        out.append(TexturedQuad(corner, eu, ev, col.reshape(h, w, 3)))
    return out


# ---------------------------------------------------------------------------
# the renderer


class ColorRenderer:
    """Colour views of textured parts over a textured background, through pyrender.

    Args:
        meshes: per part ``(vertices (V, 3), faces (F, 3))`` in the part frame.
        textures: per part a solid texture ``(N, 3) part-frame points [,
            footprint (N,)] -> (N, 3)`` BGR in [0, 1] (e.g.
            :func:`mvtrack.textures.outfit`).
        cameras: :class:`mvtrack.camera.Camera` sequence (pinhole; distortion
            is ignored, the simulator distorts afterwards).
        background: :class:`TexturedQuad` list, drawn once per camera.
        bg_color: BGR in [0, 1] where no background quad is seen.
        shading: ``"lambert"`` or ``"flat"``.
        footprint: metres per pixel at which the textures are baked (None:
            :func:`nominal_footprint` of the cameras).
        texel: atlas texel (m); None: ``footprint / TEXELS_PER_PIXEL``.
        platform: GL platform (``"egl"`` | ``"osmesa"`` | None: see
            :func:`mvtrack.render.gl_context`).
        near: near clipping plane (m).
    """

    def __init__(self, meshes: Sequence, textures: Sequence[Callable], cameras: Sequence, *,
                 background: Sequence[TexturedQuad] = (), bg_color=(0.0, 0.0, 0.0),
                 shading: str = "lambert", footprint: float | None = None, texel: float | None = None,
                 platform: str | None = None, near: float = NEAR):
        import trimesh

        if shading not in SHADINGS:
            raise RenderError(f"shading: expected one of {', '.join(SHADINGS)}, got {shading!r}")
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise RenderError("no cameras to render")
        if len(meshes) != len(textures):
            raise RenderError(f"{len(meshes)} meshes but {len(textures)} textures")
        if len(meshes) > 255:
            raise RenderError(f"at most 255 parts fit uint8 labels, got {len(meshes)}")
        for c in self.cameras:
            if abs(float(c.K[0, 1])) > MAX_SKEW:
                raise RenderError(f"camera {c.name}: pyrender cannot model a skewed K (K[0,1]={float(c.K[0, 1])})")
        self.shading = shading
        self.near = float(near)
        self.footprint = float(footprint) if footprint is not None else nominal_footprint(self.cameras)
        self.texel = float(texel) if texel is not None else self.footprint / TEXELS_PER_PIXEL
        self.bg_color = np.asarray(bg_color, float).reshape(3)
        self.cull_back = all(trimesh.Trimesh(np.asarray(v, float), np.asarray(f), process=False).is_volume
                             for v, f in meshes)
        self._ctx = gl_context(platform)
        self.platform = self._ctx.platform
        import pyrender

        self._pyrender = pyrender
        margin = atlas_margin(self.footprint, self.texel)
        self.atlases = [build_atlas(v, f, self.texel, margin) for v, f in meshes]
        self._build_body_scene(textures)
        self.backgrounds = self._render_backgrounds(list(background))
        log.info("render colour: pyrender %s, %d parts (%d texels, texel %.1f mm, footprint %.1f mm), "
                 "%d background quads, %s shading", self.platform, len(meshes),
                 sum(len(a.texel_rows) for a in self.atlases), self.texel * 1e3, self.footprint * 1e3,
                 len(background), shading)

    @classmethod
    def from_body(cls, body, textures: Sequence[Callable], cameras: Sequence, **kw) -> "ColorRenderer":
        """A renderer of the parts of a :class:`mvtrack.body.Body` (body order)."""
        return cls([(p.vertices, p.faces) for p in body.parts], textures, cameras, **kw)

    # ---- scenes ----------------------------------------------------------------------
    def _texture(self, image_bgr: np.ndarray, mipmap: bool):
        pr = self._pyrender
        from pyrender.constants import GLTF

        if mipmap:
            sampler = pr.Sampler(wrapS=GLTF.CLAMP_TO_EDGE, wrapT=GLTF.CLAMP_TO_EDGE)
        else:
            sampler = pr.Sampler(magFilter=GLTF.LINEAR, minFilter=GLTF.LINEAR,
                                 wrapS=GLTF.CLAMP_TO_EDGE, wrapT=GLTF.CLAMP_TO_EDGE)
        # RGBA: pyrender leaves GL_UNPACK_ALIGNMENT at 4, which skews RGB rows of a width not a multiple of 4
        rgba = np.concatenate([_to_u8(image_bgr)[..., ::-1], np.full(image_bgr.shape[:2] + (1,), 255, np.uint8)],
                              axis=2)
        return pr.Texture(source=np.ascontiguousarray(rgba), source_channels="RGBA", sampler=sampler)

    def _add_cameras(self, scene, cameras=None) -> list:
        pr = self._pyrender
        nodes = []
        for c in self.cameras if cameras is None else cameras:
            fx, fy, cx, cy = gl_intrinsics(c.K)
            cam = pr.IntrinsicsCamera(fx, fy, cx, cy, znear=self.near, zfar=FAR)
            nodes.append(scene.add(cam, pose=gl_camera_pose(c.T_world_cam), name=c.name))
        return nodes

    def _build_body_scene(self, textures) -> None:
        pr = self._pyrender
        scene = pr.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(AMBIENT,) * 3)
        self._part_nodes = []
        self._seg_map = {}
        for j, (atlas, texture) in enumerate(zip(self.atlases, textures)):
            w, h = atlas.size
            img = np.zeros((h, w, 3))
            img[atlas.texel_rows, atlas.texel_cols] = bake(texture, atlas.texel_points, self.footprint)
            if self.shading == "lambert":
                img = srgb_encode(img)  # pyrender's lit shader decodes sRGB
            material = pr.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), metallicFactor=0.0,
                                                    roughnessFactor=1.0, baseColorTexture=self._texture(img, False),
                                                    doubleSided=not self.cull_back)
            n = len(atlas.positions)
            prim = pr.Primitive(positions=atlas.positions, normals=atlas.normals, texcoord_0=atlas.uv,
                                indices=np.arange(n, dtype=np.uint32).reshape(-1, 3), material=material)
            node = scene.add(pr.Mesh([prim], name=f"part{j}"), name=f"part{j}")
            self._part_nodes.append(node)
            self._seg_map[node] = (j + 1, 0, 0)
        light = pr.DirectionalLight(color=np.ones(3), intensity=LIGHT_INTENSITY)
        scene.add(light, pose=_light_pose(LIGHT_DIR))  # pyrender lights shine along their node's -z
        self._cam_nodes = self._add_cameras(scene)
        self._scene = scene

    def _render_backgrounds(self, quads: list[TexturedQuad]) -> list[np.ndarray]:
        """(H, W, 3) float32 BGR background of every camera."""
        if not quads:
            return [np.broadcast_to(self.bg_color.astype(np.float32), (c.height, c.width, 3)).copy()
                    for c in self.cameras]
        pr = self._pyrender
        bg = tuple(self.bg_color[::-1]) + (1.0,)
        scene = pr.Scene(bg_color=bg, ambient_light=(1.0, 1.0, 1.0))
        for k, q in enumerate(quads):
            corner, eu, ev = (np.asarray(x, float) for x in (q.corner, q.edge_u, q.edge_v))
            pos = np.stack([corner, corner + eu, corner + eu + ev, corner + ev]).astype(np.float32)
            uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)  # image row 0 at t = 0 (GL v = 1)
            material = pr.MetallicRoughnessMaterial(baseColorTexture=self._texture(q.image, True), doubleSided=True)
            prim = pr.Primitive(positions=pos, texcoord_0=uv, indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
                                material=material)
            scene.add(pr.Mesh([prim], name=f"background{k}"))
        k = BACKGROUND_SUPERSAMPLE
        big = [c.scaled(k) for c in self.cameras]
        cams = self._add_cameras(scene, big)
        out = []
        with self._ctx.lock:
            for c, cb, node in zip(self.cameras, big, cams):
                scene.main_camera_node = node
                set_viewport(self._ctx, cb.size)
                color, _ = self._ctx.offscreen.render(scene, pr.RenderFlags.FLAT)
                img = color[..., ::-1].astype(np.float32) / 255.0
                out.append(img.reshape(c.height, k, c.width, k, 3).mean(axis=(1, 3)))
        return out

    # ---- public ----------------------------------------------------------------------
    def _check(self, T_world_part, cam_index):
        T = np.asarray(T_world_part, np.float64)
        P = len(self._part_nodes)
        if T.shape != (P, 4, 4):
            raise ValueError(f"T_world_part: expected shape ({P}, 4, 4), got {T.shape}")
        i = int(cam_index)
        if not 0 <= i < len(self.cameras):
            raise IndexError(f"cam_index {cam_index} out of range for {len(self.cameras)} cameras")
        return T, i

    def _draw(self, T: np.ndarray, i: int, flags, seg_map=None) -> tuple[np.ndarray, np.ndarray]:
        for node, Tj in zip(self._part_nodes, T):
            self._scene.set_pose(node, Tj)
        self._scene.main_camera_node = self._cam_nodes[i]
        set_viewport(self._ctx, self.cameras[i].size)
        return self._ctx.offscreen.render(self._scene, flags, seg_node_map=seg_map)

    def render_layers(self, T_world_part: np.ndarray, cam_index: int) -> tuple[np.ndarray, np.ndarray]:
        """The body alone in view ``cam_index``: colour (H, W, 3) float32 BGR (linear,
        un-premultiplied; 0 where uncovered) and coverage (H, W) float32 in [0, 1]."""
        fg, alpha, v, u = self._layers(T_world_part, cam_index)
        out = np.zeros(alpha.shape + (3,), np.float32)
        out[v, u] = fg
        return out, alpha

    def _layers(self, T_world_part, cam_index):
        """Covered pixels only: (N, 3) linear BGR, (H, W) coverage, (N,) rows, (N,) columns."""
        pr = self._pyrender
        T, i = self._check(T_world_part, cam_index)
        flags = pr.RenderFlags.RGBA | (pr.RenderFlags.FLAT if self.shading == "flat" else 0)
        with self._ctx.lock:
            rgba, depth = self._draw(T, i, flags)
        if rgba.shape[2] == 4:  # EGL: a multisampled off-screen framebuffer, alpha = coverage
            alpha = rgba[..., 3].astype(np.float32) / 255.0
        else:  # OSMesa draws into its default framebuffer (RGB, one sample): coverage from depth
            alpha = (depth > 0).astype(np.float32)
        v, u = np.nonzero(alpha)
        fg = np.minimum(rgba[v, u, 2::-1].astype(np.float32) / (255.0 * alpha[v, u, None]), 1.0)
        if self.shading == "lambert":
            fg = np.power(fg, np.float32(GAMMA))
        return fg, alpha, v, u

    def render(self, T_world_part: np.ndarray, cam_index: int) -> np.ndarray:
        """View ``cam_index`` of the posed parts over the background.

        Args:
            T_world_part: (P, 4, 4) pose of every part.
            cam_index: camera index.

        Returns:
            (H, W, 3) float32 BGR in [0, 1].
        """
        fg, alpha, v, u = self._layers(T_world_part, cam_index)
        out = self.backgrounds[int(cam_index)].copy()
        a = alpha[v, u, None]
        out[v, u] = fg * a + out[v, u] * (1.0 - a)
        return out

    def render_labels(self, T_world_part: np.ndarray, cam_index: int) -> np.ndarray:
        """Region image of the same scene: (H, W) uint8, 0 background, j + 1 part j (SEG mode, exact)."""
        T, i = self._check(T_world_part, cam_index)
        with self._ctx.lock:
            color, _ = self._draw(T, i, self._pyrender.RenderFlags.SEG, self._seg_map)
        return np.ascontiguousarray(color[..., 0])


def _light_pose(direction) -> np.ndarray:
    """(4, 4) pose whose z axis is ``direction`` (towards the light)."""
    z = np.asarray(direction, float)
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return T
