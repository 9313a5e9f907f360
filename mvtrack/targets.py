"""Calibration targets (``target.yaml``, CONVENTIONS.md section 5).

Three kinds, each a frozen dataclass built at load time:

- :class:`ChessboardTarget`: ``inner_corners: [cols, rows]`` (inner corners per
  row, per column), ``square`` (m), optional ``margin`` (white border, m).
- :class:`CharucoTarget`: ``squares: [cols, rows]``, ``square``, ``marker`` (m),
  ``dictionary`` (an OpenCV ArUco dictionary name), optional ``legacy``
  (OpenCV's pre-4.6 layout of boards with an even number of rows).
- :class:`ObjectTarget`: a polyhedral object, ``mesh: file.ply`` (vertices in
  the target frame, m; any file trimesh reads) or ``box: [lx, ly, lz]``, with
  optional ``colors`` (RGB 0-255 per planar face; box faces in the order
  +x, -x, +y, -y, +z, -z) that let the calibration derive its own rough guess.

Board frames: origin at the first inner corner (ChArUco: the first chessboard
corner, OpenCV's corner id 0), x along a row, y along a column, z = x × y. The
printed side is the one seen with z pointing away from the viewer (as the board
image is seen on screen: x right, y down, z into the screen). A box target has
its origin at the centre of its bottom face, x, y, z along its edges
``lx, ly, lz``: standing on the floor, its frame is already z up.

No OpenCV, trimesh or file I/O beyond reading the YAML and mesh at load time.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Union

import numpy as np

from .schema import Node, load_yaml, parse_yaml

TARGET_KINDS = ("chessboard", "charuco", "object")
#: Smallest number of inner corners along a board side (OpenCV needs > 2).
MIN_INNER_CORNERS = 3
#: Dihedral angle (rad) above which a mesh edge is a ridge (a feature edge).
RIDGE_ANGLE = np.deg2rad(20.0)
#: Faces whose normals differ by less than this (rad) are merged into one planar facet.
COPLANAR_ANGLE = np.deg2rad(1.0)
#: Box face colours (RGB) used by the simulator when a box target gives none:
#: +x red, -x green, +y blue, -y yellow, +z magenta, -z cyan.
DEFAULT_BOX_COLORS_RGB = ((200, 40, 40), (40, 170, 60), (40, 70, 200),
                          (210, 190, 40), (180, 50, 170), (40, 170, 180))


def _frozen(a, dtype=float) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ChessboardTarget:
    """A plain chessboard.

    Attributes:
        inner_corners: ``(cols, rows)``: inner corners per row, per column.
        square: side of one square (m).
        margin: white border around the squares (m), default one square.
        source: the file it came from (for messages).
    """

    inner_corners: tuple[int, int]
    square: float
    margin: float = 0.0
    source: str = "target.yaml"
    kind: str = field(default="chessboard", init=False)

    def __post_init__(self):
        if self.margin <= 0:
            object.__setattr__(self, "margin", self.square)

    @property
    def cols(self) -> int:
        return self.inner_corners[0]

    @property
    def rows(self) -> int:
        return self.inner_corners[1]

    @property
    def n_points(self) -> int:
        return self.cols * self.rows

    @property
    def symmetric(self) -> bool:
        """True when a 180° turn maps the square colours onto themselves.

        With one odd and one even dimension of inner corners (cols + rows odd)
        the turned board shows the opposite colours at its first corner, so the
        corner order is unambiguous; otherwise flips are resolved across views.
        """
        return (self.cols + self.rows) % 2 == 0

    def points(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame, row-major (``i = r * cols + c``)."""
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        p = np.zeros((self.n_points, 3))
        p[:, 0] = c.ravel() * self.square
        p[:, 1] = r.ravel() * self.square
        return p

    def ids(self) -> np.ndarray:
        return np.arange(self.n_points)

    def squares_extent(self) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` of the squares in the board frame (m)."""
        s = self.square
        return (-s, -s, self.cols * s, self.rows * s)

    def plate_extent(self) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` of the board plate (squares plus margin)."""
        x0, y0, x1, y1 = self.squares_extent()
        m = self.margin
        return (x0 - m, y0 - m, x1 + m, y1 + m)

    def flip_permutation(self) -> np.ndarray:
        """(N,) corner index map of the 180° turn: corner ``i`` becomes ``perm[i]``."""
        return np.arange(self.n_points)[::-1].copy()

    def describe(self) -> str:
        return f"chessboard {self.cols}x{self.rows} inner corners, {self.square * 1000:g} mm squares"


@dataclass(frozen=True)
class CharucoTarget:
    """A ChArUco board (chessboard with ArUco markers in its white squares).

    Attributes:
        squares: ``(cols, rows)`` squares.
        square, marker: square and marker side (m).
        dictionary: OpenCV dictionary name, e.g. ``DICT_5X5_100``.
        legacy: OpenCV's legacy layout (boards made before OpenCV 4.6).
        margin: white border around the squares (m), default one square.
    """

    squares: tuple[int, int]
    square: float
    marker: float
    dictionary: str
    legacy: bool = False
    margin: float = 0.0
    source: str = "target.yaml"
    kind: str = field(default="charuco", init=False)

    def __post_init__(self):
        if self.margin <= 0:
            object.__setattr__(self, "margin", self.square)

    @property
    def inner_corners(self) -> tuple[int, int]:
        return (self.squares[0] - 1, self.squares[1] - 1)

    @property
    def n_points(self) -> int:
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    @property
    def n_markers(self) -> int:
        return (self.squares[0] * self.squares[1]) // 2

    symmetric = False  # markers make every view unambiguous

    def points(self) -> np.ndarray:
        """(N, 3) chessboard corners in the board frame, index = OpenCV's ChArUco id."""
        cols, rows = self.inner_corners
        c, r = np.meshgrid(np.arange(cols), np.arange(rows))
        p = np.zeros((self.n_points, 3))
        p[:, 0] = c.ravel() * self.square
        p[:, 1] = r.ravel() * self.square
        return p

    def ids(self) -> np.ndarray:
        return np.arange(self.n_points)

    def squares_extent(self) -> tuple[float, float, float, float]:
        s = self.square
        return (-s, -s, (self.squares[0] - 1) * s, (self.squares[1] - 1) * s)

    def plate_extent(self) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = self.squares_extent()
        m = self.margin
        return (x0 - m, y0 - m, x1 + m, y1 + m)

    def cv_dictionary(self):
        import cv2

        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``; its frame is ours shifted by one square."""
        import cv2

        board = cv2.aruco.CharucoBoard(tuple(self.squares), self.square, self.marker,
                                       self.cv_dictionary())
        if self.legacy:
            board.setLegacyPattern(True)
        return board

    def describe(self) -> str:
        return (f"charuco {self.squares[0]}x{self.squares[1]} squares, {self.square * 1000:g} mm "
                f"squares, {self.marker * 1000:g} mm markers, {self.dictionary}")


@dataclass(frozen=True)
class ObjectTarget:
    """A polyhedral calibration object (the paper's section 2.3).

    Attributes:
        vertices: (V, 3) in the target frame (m).
        triangles: (T, 3) int.
        facets: planar faces, each a tuple of triangle indices.
        facet_loops: per facet the (k,) vertex indices of its outline, in the
            order that runs counter-clockwise seen from outside (right-hand
            rule about the outward normal).
        facet_normals: (F, 3) outward unit normals.
        facet_colors: (F, 3) BGR uint8 or ``None`` when the file gives none.
        edges: (E, 2) vertex indices of the ridges (feature edges).
        edge_facets: (E, 2) the two facets meeting at each ridge (-1: open edge).
        box: ``(lx, ly, lz)`` for a box target, else ``None``.
        convex: whether every facet's plane has the whole object behind it.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    facets: tuple[tuple[int, ...], ...]
    facet_loops: tuple[tuple[int, ...], ...]
    facet_normals: np.ndarray
    facet_colors: np.ndarray | None
    edges: np.ndarray
    edge_facets: np.ndarray
    box: tuple[float, float, float] | None = None
    convex: bool = True
    source: str = "target.yaml"
    kind: str = field(default="object", init=False)

    symmetric = False

    @property
    def n_points(self) -> int:
        return len(self.vertices)

    def points(self) -> np.ndarray:
        return np.array(self.vertices)

    def facet_colors_or_default(self) -> np.ndarray:
        """(F, 3) BGR colours: the target's, else a fixed palette (for rendering)."""
        if self.facet_colors is not None:
            return np.array(self.facet_colors)
        pal = np.array(DEFAULT_BOX_COLORS_RGB, np.uint8)[:, ::-1]
        return pal[np.arange(len(self.facets)) % len(pal)]

    def size(self) -> float:
        """Diagonal of the bounding box (m)."""
        return float(np.linalg.norm(np.ptp(self.vertices, axis=0)))

    def describe(self) -> str:
        if self.box is not None:
            return "box {:g} x {:g} x {:g} m".format(*self.box)
        return f"object mesh ({len(self.vertices)} vertices, {len(self.facets)} faces)"


Target = Union[ChessboardTarget, CharucoTarget, ObjectTarget]


# ---- polyhedra ---------------------------------------------------------------------
def box_object(lx: float, ly: float, lz: float, colors_bgr=None,
               source: str = "target.yaml") -> ObjectTarget:
    """An axis-aligned box, origin at the centre of its bottom face.

    Facets in the order +x, -x, +y, -y, +z, -z.
    """
    hx, hy = lx / 2, ly / 2
    V = np.array([[x, y, z] for z in (0.0, lz) for y in (-hy, hy) for x in (-hx, hx)])
    # vertex index = 4 * iz + 2 * iy + ix
    quads = [(1, 3, 7, 5), (0, 4, 6, 2), (2, 6, 7, 3), (0, 1, 5, 4), (4, 5, 7, 6), (0, 2, 3, 1)]
    return _object_from_polygons(V, quads, colors_bgr, box=(lx, ly, lz), source=source)


def _object_from_polygons(V, polygons, colors_bgr, box=None, source="target.yaml") -> ObjectTarget:
    """Planar convex polygons (CCW from outside) -> ObjectTarget (fan triangulation)."""
    V = np.asarray(V, float)
    tris, facets, normals = [], [], []
    for loop in polygons:
        idx = []
        for k in range(1, len(loop) - 1):
            idx.append(len(tris))
            tris.append((loop[0], loop[k], loop[k + 1]))
        facets.append(tuple(idx))
        n = np.cross(V[loop[1]] - V[loop[0]], V[loop[2]] - V[loop[0]])
        normals.append(n / np.linalg.norm(n))
    edge_map: dict[tuple[int, int], list[int]] = {}
    for f, loop in enumerate(polygons):
        for k in range(len(loop)):
            a, b = loop[k], loop[(k + 1) % len(loop)]
            edge_map.setdefault((min(a, b), max(a, b)), []).append(f)
    edges, edge_facets = [], []
    for (a, b), fs in edge_map.items():
        if len(fs) == 1:
            fs = fs + [-1]
        elif np.dot(normals[fs[0]], normals[fs[1]]) > np.cos(RIDGE_ANGLE):
            continue
        edges.append((a, b))
        edge_facets.append(fs[:2])
    normals = np.array(normals)
    convex = all(np.all((V - V[loop[0]]) @ normals[f] <= 1e-9 * max(1.0, np.abs(V).max()))
                 for f, loop in enumerate(polygons))
    return ObjectTarget(
        vertices=_frozen(V), triangles=_frozen(tris, int), facets=tuple(facets),
        facet_loops=tuple(tuple(int(i) for i in lp) for lp in polygons),
        facet_normals=_frozen(normals),
        facet_colors=None if colors_bgr is None else _frozen(colors_bgr, np.uint8),
        edges=_frozen(np.array(edges, int).reshape(-1, 2), int),
        edge_facets=_frozen(np.array(edge_facets, int).reshape(-1, 2), int),
        box=box, convex=convex, source=source)


def _ordered_loop(edges: list[tuple[int, int]]) -> list[int] | None:
    """Chain undirected boundary edges into one closed vertex loop (None if not one loop)."""
    nbr: dict[int, list[int]] = {}
    for a, b in edges:
        nbr.setdefault(a, []).append(b)
        nbr.setdefault(b, []).append(a)
    if any(len(v) != 2 for v in nbr.values()):
        return None
    start = edges[0][0]
    loop, prev, cur = [start], None, start
    while True:
        a, b = nbr[cur]
        nxt = a if a != prev else b
        if nxt == start:
            break
        loop.append(nxt)
        prev, cur = cur, nxt
        if len(loop) > len(nbr):
            return None
    return loop if len(loop) == len(nbr) else None


def mesh_object(vertices, triangles, triangle_colors_bgr=None, source="target.yaml") -> ObjectTarget:
    """A closed triangle mesh -> planar facets (coplanar neighbours merged), ridges, loops.

    ``triangle_colors_bgr``: (T, 3) optional per-triangle colours; a facet takes
    the colour of its first triangle.
    """
    V = np.asarray(vertices, float)
    T = np.asarray(triangles, int)
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    area2 = np.linalg.norm(n, axis=1)
    keep = area2 > 1e-12
    T, n = T[keep], n[keep] / area2[keep, None]
    if triangle_colors_bgr is not None:
        triangle_colors_bgr = np.asarray(triangle_colors_bgr)[keep]
    # triangle adjacency over shared edges
    emap: dict[tuple[int, int], list[int]] = {}
    for t, tri in enumerate(T):
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            emap.setdefault((min(a, b), max(a, b)), []).append(t)
    parent = list(range(len(T)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for (a, b), ts in emap.items():
        if len(ts) == 2 and np.dot(n[ts[0]], n[ts[1]]) > np.cos(COPLANAR_ANGLE):
            parent[find(ts[0])] = find(ts[1])
    groups: dict[int, list[int]] = {}
    for t in range(len(T)):
        groups.setdefault(find(t), []).append(t)
    facets = list(groups.values())
    facet_of = np.empty(len(T), int)
    for f, ts in enumerate(facets):
        facet_of[ts] = f
    loops, normals = [], []
    for f, ts in enumerate(facets):
        normal = n[ts].mean(axis=0)
        normal /= np.linalg.norm(normal)
        normals.append(normal)
        bnd = [(a, b) for (a, b), tt in emap.items()
               if sum(facet_of[t] == f for t in tt) == 1 and any(facet_of[t] == f for t in tt)]
        loop = _ordered_loop(bnd) if bnd else None
        if loop is None:
            loops.append(())
            continue
        # orient counter-clockwise about the outward normal
        P = V[loop]
        s = np.cross(P - P.mean(axis=0), np.roll(P, -1, axis=0) - P.mean(axis=0)).sum(axis=0)
        if np.dot(s, normal) < 0:
            loop = loop[::-1]
        # drop collinear loop vertices (fan triangulation leftovers)
        P = V[loop]
        d1 = np.roll(P, -1, axis=0) - P
        d0 = P - np.roll(P, 1, axis=0)
        cr = np.linalg.norm(np.cross(d0, d1), axis=1)
        loops.append(tuple(int(v) for v, c in zip(loop, cr) if c > 1e-9 * max(1.0, np.abs(P).max())))
    edges, edge_facets = [], []
    for (a, b), ts in emap.items():
        fs = sorted({int(facet_of[t]) for t in ts})
        if len(fs) == 1 and len(ts) == 2:
            continue  # interior edge of a facet
        if len(fs) == 1:
            fs = [fs[0], -1]
        elif np.dot(normals[fs[0]], normals[fs[1]]) > np.cos(RIDGE_ANGLE):
            continue
        edges.append((a, b))
        edge_facets.append(fs[:2])
    normals = np.array(normals)
    convex = all(np.all((V - V[facets_v[0]]) @ normals[f] <= 1e-6 * max(1.0, np.abs(V).max()))
                 for f, facets_v in enumerate([T[ts[0]] for ts in facets]))
    colors = None
    if triangle_colors_bgr is not None:
        colors = np.array([triangle_colors_bgr[ts[0]] for ts in facets], np.uint8)
    return ObjectTarget(
        vertices=_frozen(V), triangles=_frozen(T, int), facets=tuple(tuple(ts) for ts in facets),
        facet_loops=tuple(loops), facet_normals=_frozen(normals),
        facet_colors=None if colors is None else _frozen(colors, np.uint8),
        edges=_frozen(np.array(edges, int).reshape(-1, 2), int),
        edge_facets=_frozen(np.array(edge_facets, int).reshape(-1, 2), int),
        convex=convex, source=source)


# ---- loading -----------------------------------------------------------------------
def _pair(node: Node, min_value: int) -> tuple[int, int]:
    entries = node.list()
    if len(entries) != 2:
        raise node.error(f"expected [cols, rows], got {len(entries)} entries")
    a, b = (e.int(min=min_value) for e in entries)
    return (a, b)


def _colors(node: Node, n: int) -> np.ndarray:
    entries = node.list()
    if len(entries) != n:
        raise node.error(f"expected {n} colours (one per face), got {len(entries)}")
    out = []
    for e in entries:
        c = e.array((3,))
        if np.any(c < 0) or np.any(c > 255):
            raise e.error("expected RGB values in 0..255")
        out.append(c[::-1])
    return np.array(out, np.uint8)


def target_from_node(root: Node, base_dir: str | None = None) -> Target:
    root.mapping(required=["kind"], optional=["inner_corners", "square", "squares", "marker",
                                              "dictionary", "legacy", "margin", "mesh", "box",
                                              "colors"])
    kind = root["kind"].str(TARGET_KINDS)
    allowed = {"chessboard": {"kind", "inner_corners", "square", "margin"},
               "charuco": {"kind", "squares", "square", "marker", "dictionary", "legacy", "margin"},
               "object": {"kind", "mesh", "box", "colors"}}[kind]
    for key in root.keys():
        if key not in allowed:
            raise root[key].error(f"not a key of kind {kind} (allowed: {', '.join(sorted(allowed))})")
    margin = root["margin"].float(positive=True) if root.has("margin") else 0.0
    if kind == "chessboard":
        cols, rows = _pair(root["inner_corners"], MIN_INNER_CORNERS)
        if cols == rows:
            raise root["inner_corners"].error(
                f"a square {cols}x{rows} board has no defined orientation; "
                "use a board with different corner counts per row and column")
        return ChessboardTarget((cols, rows), root["square"].float(positive=True), margin,
                                source=root.source)
    if kind == "charuco":
        cols, rows = _pair(root["squares"], MIN_INNER_CORNERS)
        square = root["square"].float(positive=True)
        marker = root["marker"].float(positive=True)
        if marker >= square:
            raise root["marker"].error(f"marker ({marker} m) must be smaller than square ({square} m)")
        dnode = root["dictionary"]
        name = dnode.str()
        import cv2

        if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
            known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
            raise dnode.error(f"unknown ArUco dictionary {name!r} (known: {', '.join(known)})")
        legacy = root["legacy"].bool() if root.has("legacy") else False
        t = CharucoTarget((cols, rows), square, marker, name, legacy, margin, source=root.source)
        n_dict = t.cv_dictionary().bytesList.shape[0]
        if t.n_markers > n_dict:
            raise dnode.error(f"{name} holds {n_dict} markers, a {cols}x{rows} board needs "
                              f"{t.n_markers}")
        return t
    # object
    if root.has("mesh") == root.has("box"):
        raise root.error("an object target needs exactly one of mesh or box")
    if root.has("box"):
        bn = root["box"]
        dims = bn.array((3,))
        if np.any(dims <= 0):
            raise bn.error(f"box sides must be positive, got {dims.tolist()}")
        colors = _colors(root["colors"], 6) if root.has("colors") else None
        return box_object(*dims, colors_bgr=colors, source=root.source)
    mnode = root["mesh"]
    path = mnode.str()
    if base_dir is not None and not os.path.isabs(path):
        path = os.path.join(base_dir, path)
    import trimesh

    if not os.path.isfile(path):
        raise mnode.error(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types
        raise mnode.error(f"cannot read mesh {path}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise mnode.error(f"mesh {path} holds no triangles")
    tri_colors = None
    if getattr(mesh.visual, "kind", None) == "face":
        tri_colors = np.asarray(mesh.visual.face_colors)[:, 2::-1]
    obj = mesh_object(mesh.vertices, mesh.faces, tri_colors, source=root.source)
    if root.has("colors"):
        obj = _with_colors(obj, _colors(root["colors"], len(obj.facets)))
    return obj


def _with_colors(obj: ObjectTarget, colors_bgr: np.ndarray) -> ObjectTarget:
    from dataclasses import replace

    return replace(obj, facet_colors=_frozen(colors_bgr, np.uint8))


def load_target(path: str | os.PathLike) -> Target:
    """Read and validate a ``target.yaml``."""
    return target_from_node(load_yaml(path), os.path.dirname(os.path.abspath(os.fspath(path))))


def parse_target(text: str, source: str = "target.yaml", base_dir: str | None = None) -> Target:
    return target_from_node(parse_yaml(text, source), base_dir)


def target_to_dict(target: Target) -> dict:
    """The YAML mapping of a board or box target (meshes: not representable)."""
    if isinstance(target, ChessboardTarget):
        return {"kind": "chessboard", "inner_corners": list(target.inner_corners),
                "square": target.square, "margin": target.margin}
    if isinstance(target, CharucoTarget):
        d = {"kind": "charuco", "squares": list(target.squares), "square": target.square,
             "marker": target.marker, "dictionary": target.dictionary, "margin": target.margin}
        if target.legacy:
            d["legacy"] = True
        return d
    if target.box is None:
        raise ValueError("a mesh target is written as its mesh file, not as YAML")
    d = {"kind": "object", "box": [float(v) for v in target.box]}
    if target.facet_colors is not None:
        d["colors"] = [[int(v) for v in c[::-1]] for c in target.facet_colors]
    return d
