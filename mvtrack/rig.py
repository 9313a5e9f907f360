"""The camera rig (``rig.yaml``, CONVENTIONS.md section 3): load, validate, write."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np
import yaml

from .camera import Camera
from .fileio import atomic_write_text
from .schema import Node, load_yaml, parse_yaml

LAYOUT_KINDS = ("quad", "separate")
QUAD_TILES = 4


@dataclass(frozen=True)
class Layout:
    """How views are stored: ``quad`` (one video, 2x2 tiles) or ``separate``.

    ``tiles``: camera names top-left, top-right, bottom-left, bottom-right
    (``None`` for an empty tile); empty for ``separate``.
    """

    kind: str
    tiles: tuple[str | None, ...] = ()


@dataclass(frozen=True)
class Rig:
    fps: float
    layout: Layout
    cameras: tuple[Camera, ...]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    @property
    def calibrated(self) -> bool:
        return all(c.calibrated for c in self.cameras)

    def subset(self, names: list[str]) -> "Rig":
        """The rig restricted to ``names`` (order kept as given); layout unchanged."""
        return replace(self, cameras=tuple(self.camera(n) for n in names))

    def with_cameras(self, cameras: list[Camera]) -> "Rig":
        return replace(self, cameras=tuple(cameras))

    @property
    def tile_size(self) -> tuple[int, int]:
        """(w, h) of one quad tile (all tiles share it)."""
        return self.cameras[0].size


def rig_from_node(root: Node, require_calibration: bool = True) -> Rig:
    root.mapping(required=["fps", "layout", "cameras"])
    fps = root["fps"].float(positive=True)
    lay = root["layout"]
    kind = lay.mapping(required=["kind"], optional=["tiles"])["kind"].str(LAYOUT_KINDS)
    cams_node = root["cameras"]
    cams_node.mapping()
    if not cams_node.keys():
        raise cams_node.error("expected at least one camera")
    cameras = []
    for name, c in cams_node.items():
        cameras.append(_camera_from_node(name, c, require_calibration))
    names = [c.name for c in cameras]
    tiles: tuple[str | None, ...] = ()
    if kind == "quad":
        tn = lay["tiles"]
        entries = tn.list()
        if len(entries) != QUAD_TILES:
            raise tn.error(f"expected {QUAD_TILES} tiles, got {len(entries)}")
        tiles = tuple(None if e.is_null() else e.str(names) for e in entries)
        used = [t for t in tiles if t is not None]
        if len(set(used)) != len(used):
            raise tn.error("a camera appears in two tiles")
        missing = [n for n in names if n not in used]
        if missing:
            raise tn.error(f"camera {missing[0]} is in no tile")
        sizes = {c.size for c in cameras}
        if len(sizes) != 1:
            raise cams_node.error(f"quad tiles must share one size, got {sorted(sizes)}")
    elif lay.has("tiles"):
        raise lay["tiles"].error("tiles is only for layout.kind: quad")
    return Rig(fps=fps, layout=Layout(kind, tiles), cameras=tuple(cameras))


def _camera_from_node(name: str, c: Node, require_calibration: bool) -> Camera:
    keys = ["size", "K", "dist", "R_world_cam", "t_world_cam"]
    c.mapping(required=["size"], optional=keys)
    size = c["size"].list()
    if len(size) != 2:
        raise c["size"].error(f"expected [width, height], got {len(size)} entries")
    w, h = (s.int(min=1) for s in size)
    have = [k for k in ("K", "R_world_cam", "t_world_cam") if c.has(k)]
    if require_calibration or have:
        for k in ("K", "R_world_cam", "t_world_cam"):
            if not c.has(k):
                raise c[k].error("missing required key (camera not calibrated)")
    if not have:
        return Camera(name=name, size=(w, h), calibrated=False)
    K = c["K"].array((3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise c["K"].error(f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise c["K"].error("expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    dist = np.zeros(5)
    if c.has("dist"):
        dn = c["dist"]
        d = dn.array((-1,))
        if len(d) not in (4, 5):
            raise dn.error(f"expected 5 coefficients [k1, k2, p1, p2, k3], got {len(d)}")
        dist[: len(d)] = d
    R = c["R_world_cam"].rotation()
    t = c["t_world_cam"].vec3()
    return Camera(name=name, size=(w, h), K=K, dist=dist, R_world_cam=R, t_world_cam=t)


def load_rig(path: str | os.PathLike, require_calibration: bool = True) -> Rig:
    """Load and validate a ``rig.yaml``."""
    return rig_from_node(load_yaml(path), require_calibration)


def parse_rig(text: str, source: str = "rig.yaml", require_calibration: bool = True) -> Rig:
    return rig_from_node(parse_yaml(text, source), require_calibration)


def _fl(a) -> list:
    return np.asarray(a, float).round(12).tolist()


def rig_to_dict(rig: Rig) -> dict:
    layout: dict = {"kind": rig.layout.kind}
    if rig.layout.kind == "quad":
        layout["tiles"] = list(rig.layout.tiles)
    cams = {}
    for c in rig.cameras:
        d: dict = {"size": [c.width, c.height]}
        if c.calibrated:
            d["K"] = _fl(c.K)
            d["dist"] = _fl(c.dist)
            d["R_world_cam"] = _fl(c.R_world_cam)
            d["t_world_cam"] = _fl(c.t_world_cam)
        cams[c.name] = d
    return {"fps": float(rig.fps), "layout": layout, "cameras": cams}


def dump_rig(rig: Rig) -> str:
    return yaml.safe_dump(rig_to_dict(rig), sort_keys=False, default_flow_style=None, width=120)


def write_rig(rig: Rig, path: str | os.PathLike) -> None:
    """Write ``rig.yaml`` atomically."""
    atomic_write_text(path, dump_rig(rig))
