"""The articulated body model (``body.yaml``, CONVENTIONS.md section 2).

A :class:`Body` is a tree of rigid :class:`Part` s in topological order (parents
before children, exactly one root). Each part frame sits at its joint; at rest
every part frame is parallel to the world. The motion parameters ("DOF") of
each part are listed in its ``dof``: the root may take ``tx ty tz rx ry rz``,
every other part a subset of ``rx ry rz`` (rotations about its own axes, the
paper's eq. 2).

:class:`StateLayout` fixes the order of the motion vector (the paper's
``Phi``): parts in body order, each part's dofs in the order
``tx ty tz rx ry rz``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import yaml

from .fileio import atomic_write_text
from .schema import Node, load_yaml, parse_yaml

DOF_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
ROT_DOFS = ("rx", "ry", "rz")
SHAPE_KINDS = ("mesh", "capsule", "tapered_cylinder", "box", "ellipsoid")
#: Segments around primitive meshes (closed polyhedra of a few hundred faces).
PRIMITIVE_SECTIONS = 20


@dataclass(frozen=True)
class Part:
    """One rigid body part.

    Attributes:
        name: part name.
        parent: parent part name, ``None`` for the root.
        joint: (3,) rest origin of the part frame: in world for the root, in
            the parent frame otherwise.
        dof: motion parameters of this part, in canonical order.
        vertices: (V, 3) mesh vertices in the part frame (m).
        faces: (F, 3) int triangle indices.
        markers: named points in the part frame.
        shape: the shape description as read (for writing back).
    """

    name: str
    parent: str | None
    joint: np.ndarray
    dof: tuple[str, ...]
    vertices: np.ndarray
    faces: np.ndarray
    markers: dict = field(default_factory=dict)
    shape: object = None


@dataclass(frozen=True)
class Body:
    name: str
    parts: tuple[Part, ...]

    @cached_property
    def names(self) -> list[str]:
        return [p.name for p in self.parts]

    @cached_property
    def index(self) -> dict[str, int]:
        return {p.name: i for i, p in enumerate(self.parts)}

    @cached_property
    def parent_index(self) -> np.ndarray:
        """(P,) parent index of each part, -1 for the root."""
        return np.array([-1 if p.parent is None else self.index[p.parent] for p in self.parts])

    @cached_property
    def joint_offsets(self) -> np.ndarray:
        """(P, 3) rest joint offsets (root: rest position in world)."""
        return np.array([p.joint for p in self.parts])

    @cached_property
    def ancestors(self) -> list[list[int]]:
        """For each part, the chain root ... part (indices, root first)."""
        out = []
        for i in range(len(self.parts)):
            chain = [i]
            while self.parent_index[chain[-1]] >= 0:
                chain.append(int(self.parent_index[chain[-1]]))
            out.append(chain[::-1])
        return out

    @cached_property
    def layout(self) -> "StateLayout":
        return StateLayout(self)

    @cached_property
    def marker_list(self) -> list[tuple[str, int, np.ndarray]]:
        """All markers as (name, part index, p_part)."""
        return [(m, i, np.asarray(p, float)) for i, part in enumerate(self.parts)
                for m, p in part.markers.items()]

    @property
    def n_triangles(self) -> int:
        return int(sum(len(p.faces) for p in self.parts))

    def with_dofs(self, dofs: dict[str, tuple[str, ...]]) -> "Body":
        """A copy with some parts' ``dof`` replaced (e.g. to freeze parts)."""
        from dataclasses import replace

        parts = tuple(replace(p, dof=tuple(dofs[p.name])) if p.name in dofs else p
                      for p in self.parts)
        return Body(self.name, parts)

    def scaled(self, s: float) -> "Body":
        """Uniformly scaled body (joint offsets, meshes and markers)."""
        from dataclasses import replace

        parts = []
        for p in self.parts:
            parts.append(replace(p, joint=p.joint * s if p.parent is not None else p.joint * np.array([1, 1, s]),
                                 vertices=p.vertices * s,
                                 markers={k: (np.asarray(v) * s).tolist() for k, v in p.markers.items()},
                                 shape=None))
        return Body(self.name, tuple(parts))


class StateLayout:
    """Explicit layout of the motion vector over the parts' dofs.

    ``columns[k] = (part index, dof name)``; ``part_slice(j)`` the columns of
    part ``j``; ``chain_columns(j)`` the columns that move a point of part j
    (its own and its ancestors').
    """

    def __init__(self, body: Body):
        self.columns: list[tuple[int, str]] = []
        self._slices = []
        for j, p in enumerate(body.parts):
            start = len(self.columns)
            self.columns.extend((j, d) for d in p.dof)
            self._slices.append(slice(start, len(self.columns)))
        self.n = len(self.columns)
        self._chain = [np.concatenate([np.arange(self._slices[a].start, self._slices[a].stop)
                                       for a in chain]).astype(np.int64) if chain else np.zeros(0, np.int64)
                       for chain in body.ancestors]
        self.labels = [f"{body.parts[j].name}.{d}" for j, d in self.columns]
        self._col_part = np.array([j for j, _ in self.columns], dtype=np.int64)
        self._col_code = np.array([DOF_NAMES.index(d) for _, d in self.columns], dtype=np.int64)

    def part_slice(self, j: int) -> slice:
        return self._slices[j]

    def chain_columns(self, j: int) -> np.ndarray:
        return self._chain[j]

    @property
    def max_chain(self) -> int:
        return max((len(c) for c in self._chain), default=0)

    def column_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(n,) part index and (n,) dof code (0..5 for tx..rz) of each column (new arrays)."""
        return self._col_part.copy(), self._col_code.copy()

    def chain_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, max_chain) columns of each part's chain, padded with -1; (P,) lengths."""
        P = len(self._chain)
        m = max(self.max_chain, 1)
        tab = -np.ones((P, m), dtype=np.int64)
        lens = np.zeros(P, dtype=np.int64)
        for j, c in enumerate(self._chain):
            tab[j, : len(c)] = c
            lens[j] = len(c)
        return tab, lens


# ---------------------------------------------------------------------------
# shapes -> meshes


def _tapered_cylinder_mesh(a, b, r0, r1, scale=(1.0, 1.0), sections=PRIMITIVE_SECTIONS, caps="round"):
    """Closed tapered cylinder (with hemispherical-ish caps when caps="round")."""
    import trimesh

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    axis = b - a
    L = float(np.linalg.norm(axis))
    if L < 1e-9:
        raise ValueError("zero-length segment")
    # profile in (radius, z) along the local z axis from 0 to L
    prof = []
    if caps == "round":
        for k in range(5, 0, -1):
            t = k / 6 * np.pi / 2
            prof.append((r0 * np.cos(t), -r0 * np.sin(t) * 0.8))
    prof.append((r0, 0.0))
    prof.append((r1, L))
    if caps == "round":
        for k in range(1, 6):
            t = k / 6 * np.pi / 2
            prof.append((r1 * np.cos(t), L + r1 * np.sin(t) * 0.8))
    prof = np.array(prof)
    # revolve
    n = sections
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rings = []
    for r, z in prof:
        rings.append(np.stack([r * np.cos(ang) * scale[0], r * np.sin(ang) * scale[1], np.full(n, z)], 1))
    pole = 0.8 * np.array([r0, r1]) if caps == "round" else np.zeros(2)
    verts = np.concatenate(rings + [np.array([[0, 0, -pole[0]], [0, 0, L + pole[1]]])])
    faces = []
    nr = len(prof)
    for i in range(nr - 1):
        for k in range(n):
            a0 = i * n + k
            a1 = i * n + (k + 1) % n
            b0 = (i + 1) * n + k
            b1 = (i + 1) * n + (k + 1) % n
            faces.append((a0, a1, b1))
            faces.append((a0, b1, b0))
    bot = nr * n
    top = nr * n + 1
    for k in range(n):
        faces.append((bot, (k + 1) % n, k))
        faces.append((top, (nr - 1) * n + k, (nr - 1) * n + (k + 1) % n))
    faces = np.array(faces)
    # rotate local z onto the axis
    z = axis / L
    tmp = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(tmp, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    # keep the cross-section's x along world x where possible (scale is x/y of the part)
    if abs(z[2]) > 0.9:
        x = np.array([1.0, 0, 0]) - z * z[0]
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    verts = verts @ R.T + a
    mesh = trimesh.Trimesh(verts, faces, process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _shape_recipe(node: Node, base_dir: str | None) -> tuple[dict, dict]:
    """Validate one shape description (no trimesh): (what it builds, as JSON-able values that key the
    mesh cache; the build arguments)."""
    node.mapping(required=["kind"], optional=["path", "from", "to", "radius", "radius_from",
                                              "radius_to", "scale", "center", "extents", "radii"])
    kind = node["kind"].str(SHAPE_KINDS)
    if kind == "mesh":
        node.mapping(required=["kind", "path"], optional=["scale"])
        rel = node["path"].str()
        path = rel if os.path.isabs(rel) or base_dir is None else os.path.join(base_dir, rel)
        if not os.path.exists(path):
            raise node["path"].error(f"mesh file not found: {path}")
        scale = node["scale"].float(positive=True) if node.has("scale") else None
        try:   # the file's bytes key the cache (a cache miss when unreadable: trimesh reports it)
            with open(path, "rb") as fh:
                digest = hashlib.sha256(fh.read()).hexdigest()
        except OSError:
            digest = None
        return ({"kind": kind, "file": os.path.basename(path), "sha256": digest, "scale": scale},
                {"kind": kind, "path": path, "scale": scale, "node": node})
    if kind in ("capsule", "tapered_cylinder"):
        allowed = ["kind", "from", "to", "scale"] + (["radius"] if kind == "capsule" else ["radius_from", "radius_to"])
        node.mapping(required=allowed[:3] + allowed[4:], optional=["scale"])
        a, b = node["from"].vec3(), node["to"].vec3()
        if np.linalg.norm(b - a) < 1e-6:
            raise node["to"].error("from and to must differ")
        if kind == "capsule":
            r0 = r1 = node["radius"].float(positive=True)
        else:
            r0 = node["radius_from"].float(positive=True)
            r1 = node["radius_to"].float(positive=True)
        sc = node["scale"].array((2,)) if node.has("scale") else np.ones(2)
        if np.any(sc <= 0):
            raise node["scale"].error("expected positive scale factors")
        caps = "round" if kind == "capsule" else "flat"
        return ({"kind": kind, "from": a.tolist(), "to": b.tolist(), "r0": r0, "r1": r1, "scale": sc.tolist(),
                 "caps": caps},
                {"kind": kind, "a": a, "b": b, "r0": r0, "r1": r1, "scale": tuple(sc), "caps": caps})
    if kind == "box":
        node.mapping(required=["kind", "extents"], optional=["center"])
        ext = node["extents"].vec3()
        if np.any(ext <= 0):
            raise node["extents"].error("expected positive extents")
        c = node["center"].vec3() if node.has("center") else np.zeros(3)
        return {"kind": kind, "extents": ext.tolist(), "center": c.tolist()}, {"kind": kind, "extents": ext, "center": c}
    # ellipsoid
    node.mapping(required=["kind", "radii"], optional=["center"])
    radii = node["radii"].vec3()
    if np.any(radii <= 0):
        raise node["radii"].error("expected positive radii")
    c = node["center"].vec3() if node.has("center") else np.zeros(3)
    return {"kind": kind, "radii": radii.tolist(), "center": c.tolist()}, {"kind": kind, "radii": radii, "center": c}


def _build_shape(args: dict):
    """The trimesh.Trimesh of one validated shape (:func:`_shape_recipe`'s build arguments)."""
    import trimesh

    kind = args["kind"]
    if kind == "mesh":
        node, path = args["node"], args["path"]
        try:
            mesh = trimesh.load(path, force="mesh", process=True)
        except Exception as exc:  # trimesh raises many types
            raise node["path"].error(f"cannot read mesh {path}: {exc}") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise node["path"].error(f"mesh {path} has no triangles")
        if not np.all(np.isfinite(mesh.vertices)):
            raise node["path"].error(f"mesh {path} has non-finite vertices")
        if args["scale"] is not None:
            mesh.apply_scale(args["scale"])
        return mesh
    if kind in ("capsule", "tapered_cylinder"):
        return _tapered_cylinder_mesh(args["a"], args["b"], args["r0"], args["r1"], args["scale"], caps=args["caps"])
    if kind == "box":
        mesh = trimesh.creation.box(extents=args["extents"])
        mesh.apply_translation(args["center"])
        return mesh
    mesh = trimesh.creation.icosphere(subdivisions=2)
    mesh.apply_scale(args["radii"])
    mesh.apply_translation(args["center"])
    return mesh


def shape_to_mesh(node: Node, base_dir: str | None):
    """One shape description -> trimesh.Trimesh (vertices in the part frame)."""
    return _build_shape(_shape_recipe(node, base_dir)[1])


def _shape_items(node: Node) -> list[Node]:
    return node.list(min_len=1) if isinstance(node.value, list) else [node]


def _build_part_mesh(builds: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a part's validated shapes (trimesh: built, concatenated)."""
    meshes = [_build_shape(b) for b in builds]
    if len(meshes) == 1:
        mesh = meshes[0]
    else:
        import trimesh

        mesh = trimesh.util.concatenate(meshes)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


# ---------------------------------------------------------------------------
# the mesh cache: a warm start neither builds the primitives nor imports trimesh (0.6 s)

#: Version of the mesh code of this module; the cache key also holds this file's bytes, the
#: versions of trimesh and numpy and numpy's CPU features (its trigonometry may differ by them).
MESH_CODE_VERSION = 1
#: Folder of the cache (default ``$XDG_CACHE_HOME/mvtrack``, else ``~/.cache/mvtrack``);
#: ``0`` or ``off`` turns the cache off.
ENV_CACHE = "MVTRACK_CACHE"
_CACHE_SALT: list[str] = []


def cache_dir() -> str | None:
    """The cache folder, None when the cache is off."""
    env = os.environ.get(ENV_CACHE, "").strip()
    if env.lower() in ("0", "off", "no", "false"):
        return None
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mvtrack")


def cache_salt() -> str:
    """What every cached mesh (and mesh check) depends on besides its own description."""
    if not _CACHE_SALT:
        try:
            from importlib.metadata import version

            trimesh_version = version("trimesh")
        except Exception:  # not installed as a distribution: no cache
            trimesh_version = None
        try:
            from numpy._core._multiarray_umath import __cpu_features__ as feats
        except ImportError:  # numpy < 2
            from numpy.core._multiarray_umath import __cpu_features__ as feats
        with open(__file__, "rb") as fh:
            code = hashlib.sha256(fh.read()).hexdigest()
        _CACHE_SALT.append(json.dumps([MESH_CODE_VERSION, code, trimesh_version, np.__version__,
                                       sorted(k for k, v in feats.items() if v)]))
    return _CACHE_SALT[0]


def cache_key(*what) -> str | None:
    """Hex key of JSON-able ``what`` (with :func:`cache_salt`); None when the cache is off."""
    if cache_dir() is None or json.loads(cache_salt())[2] is None:
        return None
    return hashlib.sha256(json.dumps([cache_salt(), what], sort_keys=True).encode()).hexdigest()


def cache_read(name: str) -> bytes | None:
    """The bytes of cache entry ``name``, None when absent or unreadable."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        with open(os.path.join(folder, name), "rb") as fh:
            return fh.read()
    except OSError:
        return None


def cache_write(name: str, data: bytes) -> None:
    """Store cache entry ``name`` atomically (a temporary file renamed); failures are ignored."""
    import tempfile

    folder = cache_dir()
    if folder is None:
        return
    tmp = None
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=folder)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, os.path.join(folder, name))
        tmp = None
    except OSError:
        pass
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _cached_mesh(key: str | None) -> tuple[np.ndarray, np.ndarray] | None:
    data = None if key is None else cache_read(f"mesh-{key}.npz")
    if data is None:
        return None
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            v, f = z["vertices"], z["faces"]
        if (v.dtype != np.float64 or v.ndim != 2 or v.shape[1] != 3 or f.dtype != np.int64 or f.ndim != 2
                or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v)
                or not np.all(np.isfinite(v))):
            return None
        return np.ascontiguousarray(v), np.ascontiguousarray(f)
    except Exception:  # a damaged entry: build instead
        return None


def _store_mesh(key: str | None, v: np.ndarray, f: np.ndarray) -> None:
    if key is None:
        return
    buf = io.BytesIO()
    np.savez(buf, vertices=v, faces=f)
    cache_write(f"mesh-{key}.npz", buf.getvalue())


def _part_mesh(shape: Node, base_dir: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of one part's shape(s): from the cache, else built with trimesh (and cached)."""
    recipes = [_shape_recipe(n, base_dir) for n in _shape_items(shape)]
    keys = [r[0] for r in recipes]
    key = None if any(k.get("sha256", "") is None for k in keys) else cache_key("part-mesh", keys)
    hit = _cached_mesh(key)
    if hit is not None:
        return hit
    v, f = _build_part_mesh([r[1] for r in recipes])
    _store_mesh(key, v, f)
    return v, f


def body_from_node(root: Node, base_dir: str | None) -> Body:
    root.mapping(required=["parts"], optional=["name"])
    name = root["name"].str() if root.has("name") else "body"
    parts_node = root["parts"]
    parts_node.mapping()
    if not parts_node.keys():
        raise parts_node.error("expected at least one part")
    seen: set[str] = set()
    parts = []
    root_count = 0
    for pname, pn in parts_node.items():
        pn.mapping(required=["parent", "joint", "dof", "shape"], optional=["markers"])
        parent = None if pn["parent"].is_null() else pn["parent"].str()
        if parent is None:
            root_count += 1
            if root_count > 1:
                raise pn["parent"].error("a second root: exactly one part may have parent null")
        else:
            if parent == pname:
                raise pn["parent"].error("a part cannot be its own parent (cycle)")
            if parent not in parts_node.value:
                raise pn["parent"].error(f"unknown parent part {parent!r}")
            if parent not in seen:
                raise pn["parent"].error(f"parent {parent!r} is listed after its child "
                                         "(parents must come first; or the tree has a cycle)")
        joint = pn["joint"].vec3()
        dn = pn["dof"]
        dofs = [d.str(DOF_NAMES if parent is None else ROT_DOFS) for d in dn.list()]
        if len(set(dofs)) != len(dofs):
            raise dn.error("a dof is listed twice")
        dof = tuple(d for d in DOF_NAMES if d in dofs)
        vertices, faces = _part_mesh(pn["shape"], base_dir)
        markers = {}
        if pn.has("markers"):
            for mname, mn in pn["markers"].items():
                markers[mname] = mn.vec3().tolist()
        parts.append(Part(name=pname, parent=parent, joint=joint, dof=dof,
                          vertices=vertices, faces=faces, markers=markers,
                          shape=pn["shape"].value))
        seen.add(pname)
    if root_count == 0:
        raise parts_node.error("no root: exactly one part must have parent null")
    return Body(name=name, parts=tuple(parts))


def load_body(path: str | os.PathLike) -> Body:
    """Load and validate ``body.yaml`` (meshes relative to its folder)."""
    path = os.fspath(path)
    return body_from_node(load_yaml(path), os.path.dirname(os.path.abspath(path)))


def parse_body(text: str, source: str = "body.yaml", base_dir: str | None = None) -> Body:
    return body_from_node(parse_yaml(text, source), base_dir)


def default_body_path() -> str:
    """The shipped 12-part body, ``configs/body_default.yaml`` of the checkout."""
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        "configs", "body_default.yaml")


def load_default_body() -> Body:
    return load_body(default_body_path())


def write_body(body: Body, path: str | os.PathLike, mesh_dir: str = "meshes") -> None:
    """Write ``body.yaml`` with every part's mesh as PLY in ``mesh_dir`` beside it.

    Meshes are always written (so scaled or fitted bodies keep their geometry).
    """
    import trimesh

    from .fileio import atomic_write_bytes

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    parts = {}
    for p in body.parts:
        rel = f"{mesh_dir}/{p.name}.ply"
        data = trimesh.Trimesh(p.vertices, p.faces, process=False).export(file_type="ply")
        atomic_write_bytes(os.path.join(folder, rel), data)
        d = {"parent": p.parent, "joint": np.round(p.joint, 9).tolist(), "dof": list(p.dof),
             "shape": {"kind": "mesh", "path": rel}}
        if p.markers:
            d["markers"] = {k: np.round(v, 9).tolist() for k, v in p.markers.items()}
        parts[p.name] = d
    text = yaml.safe_dump({"name": body.name, "parts": parts}, sort_keys=False,
                          default_flow_style=None, width=120)
    atomic_write_text(path, text)
