"""Camera files of other tools: OpenCV/EasyMocap ``intri.yml`` + ``extri.yml``, anipose ``calibration.toml``.

Conversions (CONVENTIONS.md section 1: ``p_world = R_world_cam p_cam + t_world_cam``):

- EasyMocap ``extri.yml`` holds ``Rot_<cam>`` (3x3) and ``R_<cam>`` (its
  Rodrigues vector) and ``T_<cam>`` with ``x_cam = Rot x_world + T``, so
  ``R_world_cam = Rot^T`` and ``t_world_cam = -Rot^T T``. ``intri.yml`` holds
  ``K_<cam>`` and ``dist_<cam>`` (1x5, OpenCV order) and a ``names`` list;
  image sizes are not part of the format (``H_<cam>``/``W_<cam>`` are read
  when present), so importing needs a rig for them otherwise.
- anipose ``calibration.toml`` holds one ``[cam_N]`` table per camera with
  ``name``, ``size = [w, h]``, ``matrix``, ``distortions`` (5), ``rotation``
  (Rodrigues vector, world to camera) and ``translation`` (world to camera,
  in the units of the board anipose was calibrated with: ``scale`` converts
  them to metres, e.g. 0.001 for millimetres). Fisheye cameras are refused.

Pure I/O on top of :mod:`mvtrack.rig`; errors are :class:`~mvtrack.errors.ConfigError`
naming the file and the entry.
"""

from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np

from .camera import Camera
from .errors import ConfigError
from .fileio import atomic_write_text
from .rig import Layout, Rig
from .rotations import exp_so3, log_so3, orthonormalize
from .schema import ROTATION_TOL

#: Frame rate given to an imported rig when no rig supplies one.
DEFAULT_FPS = 30.0


# ---- shared ---------------------------------------------------------------------
def _check_R(R: np.ndarray, source: str, key: str) -> np.ndarray:
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ConfigError(source, key, f"expected a finite 3x3 rotation, got shape {R.shape}")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL or np.linalg.det(R) < 0:
        raise ConfigError(source, key, f"not a rotation matrix (|R^T R - I| = {err:.3g}, "
                                       f"det {np.linalg.det(R):+.3f})")
    return orthonormalize(R)


def _check_K(K: np.ndarray, source: str, key: str) -> np.ndarray:
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ConfigError(source, key, f"expected a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ConfigError(source, key, "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def _dist5(d: np.ndarray, source: str, key: str) -> np.ndarray:
    d = np.ravel(np.asarray(d, float))
    if len(d) not in (4, 5) or not np.all(np.isfinite(d)):
        raise ConfigError(source, key, f"expected 4 or 5 distortion coefficients [k1, k2, p1, p2, k3], "
                                       f"got {len(d)}")
    return np.concatenate([d, np.zeros(5 - len(d))])


def _camera(name, size, K, dist, R_cam_world, t_cam_world) -> Camera:
    R_wc = R_cam_world.T
    return Camera(name=name, size=size, K=K, dist=dist, R_world_cam=R_wc,
                  t_world_cam=-R_wc @ np.asarray(t_cam_world, float))


def _assemble(cams: dict[str, dict], rig: Rig | None, source: str, fps: float | None) -> Rig:
    """Cameras read from a file (name -> fields) -> Rig, in the rig's order when one is given."""
    if rig is None:
        out = []
        for name, c in cams.items():
            if c.get("size") is None:
                raise ConfigError(source, name, "the file gives no image size for this camera; "
                                                "pass a rig (--rig) that has it")
            out.append(_camera(name, c["size"], c["K"], c["dist"], c["R"], c["t"]))
        return Rig(fps=float(fps or DEFAULT_FPS), layout=Layout("separate"), cameras=tuple(out))
    missing = [n for n in rig.names if n not in cams]
    if missing:
        raise ConfigError(source, "", f"no camera {missing[0]} in the file (it has "
                                      f"{', '.join(cams) or 'none'}; the rig has {', '.join(rig.names)})")
    extra = [n for n in cams if n not in rig.names]
    if extra:
        raise ConfigError(source, extra[0], f"camera not in the rig (the rig has {', '.join(rig.names)})")
    out = []
    for cam in rig.cameras:
        c = cams[cam.name]
        if c.get("size") is not None and tuple(c["size"]) != cam.size:
            raise ConfigError(source, cam.name, f"image size {c['size'][0]}x{c['size'][1]} differs from "
                                                f"the rig's {cam.width}x{cam.height}")
        out.append(_camera(cam.name, cam.size, c["K"], c["dist"], c["R"], c["t"]))
    return Rig(fps=float(fps or rig.fps), layout=rig.layout, cameras=tuple(out))


def _require_calibrated(rig: Rig, what: str) -> None:
    for c in rig.cameras:
        if not c.calibrated:
            raise ConfigError("rig", f"cameras.{c.name}", f"not calibrated; cannot export it to {what}")


# ---- OpenCV / EasyMocap YAML ----------------------------------------------------------
def _open_fs(path: str):
    import cv2

    if not os.path.exists(path):
        raise ConfigError(path, "", "file not found")
    try:
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise ConfigError(path, "", f"not an OpenCV YAML file ({str(exc).strip().splitlines()[-1]})") from None
    if not fs.isOpened():
        raise ConfigError(path, "", "cannot be opened as an OpenCV YAML file")
    return fs


def _fs_names(fs, path: str) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise ConfigError(path, "names", "missing list of camera names")
    names = []
    for i in range(node.size()):
        item = node.at(i)
        v = item.string() if item.isString() else str(int(item.real()))
        if v and v != "none":
            names.append(v)
    if not names:
        raise ConfigError(path, "names", "empty list of camera names")
    return names


def _fs_mat(fs, path: str, key: str, required: bool = True) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.empty():
        if required:
            raise ConfigError(path, key, "missing required key")
        return None
    if node.isInt() or node.isReal():
        return np.array([node.real()])
    m = node.mat() if node.isMap() else None
    if m is None:
        raise ConfigError(path, key, "expected an opencv-matrix")
    return np.asarray(m, float)


def read_opencv(intri_path: str | os.PathLike, extri_path: str | os.PathLike, rig: Rig | None = None,
                fps: float | None = None) -> Rig:
    """EasyMocap-style ``intri.yml`` + ``extri.yml`` -> Rig (sizes from ``H_``/``W_`` keys or ``rig``)."""
    ip, ep = os.fspath(intri_path), os.fspath(extri_path)
    fi, fe = _open_fs(ip), _open_fs(ep)
    try:
        names = _fs_names(fi, ip)
        enames = set(_fs_names(fe, ep))
        cams: dict[str, dict] = {}
        for n in names:
            if n not in enames:
                raise ConfigError(ep, "names", f"camera {n} of {os.path.basename(ip)} is missing")
            K = _check_K(_fs_mat(fi, ip, f"K_{n}"), ip, f"K_{n}")
            dist = _dist5(_fs_mat(fi, ip, f"dist_{n}"), ip, f"dist_{n}")
            H, W = _fs_mat(fi, ip, f"H_{n}", False), _fs_mat(fi, ip, f"W_{n}", False)
            size = None if H is None or W is None else (int(W.ravel()[0]), int(H.ravel()[0]))
            Rot = _fs_mat(fe, ep, f"Rot_{n}", False)
            if Rot is None:
                rv = _fs_mat(fe, ep, f"R_{n}")
                if rv.size != 3:
                    raise ConfigError(ep, f"R_{n}", f"expected a Rodrigues 3-vector, got {rv.size} values")
                Rot = exp_so3(rv.ravel())
            R = _check_R(Rot.reshape(3, 3) if Rot.size == 9 else Rot, ep, f"Rot_{n}")
            T = _fs_mat(fe, ep, f"T_{n}")
            if T.size != 3:
                raise ConfigError(ep, f"T_{n}", f"expected 3 values, got {T.size}")
            cams[n] = {"K": K, "dist": dist, "size": size, "R": R, "t": T.ravel()}
    finally:
        fi.release()
        fe.release()
    return _assemble(cams, rig, ip, fps)


def _yaml_matrix(key: str, m: np.ndarray) -> str:
    """One ``!!opencv-matrix`` entry as OpenCV (and EasyMocap) write it."""
    m = np.atleast_2d(np.asarray(m, float))
    data = ", ".join(repr(float(v)) for v in m.ravel())
    return (f"{key}: !!opencv-matrix\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  dt: d\n"
            f"  data: [ {data} ]\n")


def _yaml_names(names: Sequence[str]) -> str:
    return "names:\n" + "".join(f'  - "{n}"\n' for n in names)


#: OpenCV's YAML header; version 1.0 is read by every OpenCV release.
_YAML_HEADER = "%YAML:1.0\n---\n"


def dump_opencv(rig: Rig) -> tuple[str, str]:
    """The texts of EasyMocap-style ``intri.yml`` (plus ``H_``/``W_`` sizes) and ``extri.yml``."""
    _require_calibrated(rig, "OpenCV YAML")
    intri = [_YAML_HEADER, _yaml_names(rig.names)]
    extri = [_YAML_HEADER, _yaml_names(rig.names)]
    for c in rig.cameras:
        intri += [_yaml_matrix(f"K_{c.name}", c.K), _yaml_matrix(f"dist_{c.name}", np.reshape(c.dist, (1, 5))),
                  f"H_{c.name}: {int(c.height)}\n", f"W_{c.name}: {int(c.width)}\n"]
        R = np.asarray(c.R_world_cam).T
        T = (-R @ np.asarray(c.t_world_cam)).reshape(3, 1)
        extri += [_yaml_matrix(f"R_{c.name}", log_so3(R).reshape(3, 1)), _yaml_matrix(f"Rot_{c.name}", R),
                  _yaml_matrix(f"T_{c.name}", T)]
    return "".join(intri), "".join(extri)


def write_opencv(rig: Rig, intri_path: str | os.PathLike, extri_path: str | os.PathLike) -> None:
    """Rig -> EasyMocap-style ``intri.yml`` and ``extri.yml``, each written atomically."""
    intri, extri = dump_opencv(rig)
    atomic_write_text(intri_path, intri)
    atomic_write_text(extri_path, extri)


# ---- anipose TOML -----------------------------------------------------------------
def _load_toml(path: str) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ModuleNotFoundError:
            raise ConfigError(path, "", "reading TOML needs Python 3.11 (tomllib) or the tomli package") from None
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "", f"malformed TOML: {exc}") from None


def _arr(d: dict, key: str, shape: tuple[int, ...], source: str, where: str) -> np.ndarray:
    if key not in d:
        raise ConfigError(source, f"{where}.{key}", "missing required key")
    try:
        a = np.array(d[key], dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(source, f"{where}.{key}", "expected numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        want = "x".join(str(s) for s in shape)
        got = "x".join(str(s) for s in a.shape) or "a scalar"
        raise ConfigError(source, f"{where}.{key}", f"expected {want} finite numbers, got {got}")
    return a


def read_anipose(path: str | os.PathLike, rig: Rig | None = None, fps: float | None = None,
                 scale: float = 1.0) -> Rig:
    """anipose ``calibration.toml`` -> Rig; ``scale``: metres per unit of its translations."""
    p = os.fspath(path)
    data = _load_toml(p)
    sections = sorted((k for k in data if k.startswith("cam_")),
                      key=lambda k: int(k[4:]) if k[4:].isdigit() else math.inf)
    if not sections:
        raise ConfigError(p, "", "no [cam_N] tables (not an anipose calibration file?)")
    cams: dict[str, dict] = {}
    for sec in sections:
        d = data[sec]
        if not isinstance(d, dict):
            raise ConfigError(p, sec, "expected a table")
        if d.get("fisheye", False):
            raise ConfigError(p, f"{sec}.fisheye", "fisheye cameras are not supported (OpenCV 5-term model only)")
        name = str(d.get("name", sec))
        if name in cams:
            raise ConfigError(p, f"{sec}.name", f"camera name {name!r} appears twice")
        size = _arr(d, "size", (2,), p, sec)
        if np.any(size < 1) or np.any(size != np.round(size)):
            raise ConfigError(p, f"{sec}.size", f"expected [width, height] in whole pixels, got {size.tolist()}")
        K = _check_K(_arr(d, "matrix", (3, 3), p, sec), p, f"{sec}.matrix")
        if "distortions" not in d:
            raise ConfigError(p, f"{sec}.distortions", "missing required key")
        dist = _dist5(np.array(d["distortions"], float), p, f"{sec}.distortions")
        R = exp_so3(_arr(d, "rotation", (3,), p, sec))
        t = _arr(d, "translation", (3,), p, sec) * scale
        cams[name] = {"K": K, "dist": dist, "size": (int(size[0]), int(size[1])), "R": R, "t": t}
    return _assemble(cams, rig, p, fps)


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[ " + ", ".join(_toml_value(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)) + ",]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_anipose(rig: Rig, scale: float = 1.0, error: float | None = None) -> str:
    """The text of an anipose ``calibration.toml`` for ``rig`` (translations divided by ``scale``)."""
    _require_calibrated(rig, "anipose TOML")
    lines = []
    for i, c in enumerate(rig.cameras):
        R = np.asarray(c.R_world_cam).T
        t = -R @ np.asarray(c.t_world_cam) / scale
        lines += [f"[cam_{i}]",
                  f"name = {_toml_value(c.name)}",
                  f"size = {_toml_value([int(c.width), int(c.height)])}",
                  f"matrix = {_toml_value([list(map(float, row)) for row in np.asarray(c.K)])}",
                  f"distortions = {_toml_value(np.asarray(c.dist, float))}",
                  f"rotation = {_toml_value(log_so3(R))}",
                  f"translation = {_toml_value(t)}",
                  ""]
    lines += ["[metadata]", "adjusted = false"]
    if error is not None:
        lines.append(f"error = {_toml_value(float(error))}")
    return "\n".join(lines) + "\n"


def write_anipose(rig: Rig, path: str | os.PathLike, scale: float = 1.0, error: float | None = None) -> None:
    """Write ``rig`` as an anipose ``calibration.toml`` atomically."""
    atomic_write_text(path, dump_anipose(rig, scale, error))


# ---- format dispatch ---------------------------------------------------------------
FORMATS = ("opencv", "anipose")


def guess_format(paths: Sequence[str]) -> str:
    """``anipose`` for one ``.toml``, ``opencv`` for two YAML files (intri, extri)."""
    exts = [os.path.splitext(p)[1].lower() for p in paths]
    if len(paths) == 1 and exts[0] == ".toml":
        return "anipose"
    if len(paths) == 2 and all(e in (".yml", ".yaml", ".xml", ".json") for e in exts):
        return "opencv"
    raise ConfigError(", ".join(paths) or "(none)", "",
                      "give one calibration.toml (anipose) or intri.yml and extri.yml (OpenCV/EasyMocap)")


def opencv_pair(paths: Sequence[str]) -> tuple[str, str]:
    """(intri, extri) from two paths in any order (by the names, else as given)."""
    a, b = paths
    if "extri" in os.path.basename(a).lower() and "intri" in os.path.basename(b).lower():
        return b, a
    return a, b
