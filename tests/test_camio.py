"""Camera files of other tools: OpenCV/EasyMocap YAML and anipose TOML, both ways, and their errors."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from mvtrack.camera import Camera, look_at
from mvtrack.camio import dump_anipose, read_anipose, read_opencv, write_anipose, write_opencv
from mvtrack.cli import main
from mvtrack.errors import ConfigError
from mvtrack.rig import Layout, Rig, load_rig, write_rig


def make_rig() -> Rig:
    cams = []
    for i in range(3):
        a = 2 * np.pi * i / 3
        eye = np.array([4 * np.cos(a), 4 * np.sin(a), 1.5 + 0.1 * i])
        K = np.array([[500.0 + i, 0.2 * i, 319.5 + i], [0, 505.0 - i, 239.5 - i], [0, 0, 1]])
        dist = np.array([-0.1 + 0.01 * i, 0.02, 0.001 * i, -0.0005, 0.003 * i])
        cams.append(Camera(f"cam{i + 1}", (640, 480), K, dist, look_at(eye, np.array([0, 0, 1.0])), eye))
    return Rig(25.0, Layout("separate"), tuple(cams))


def assert_same(a: Rig, b: Rig, atol=1e-9):
    assert a.names == b.names
    for ca, cb in zip(a.cameras, b.cameras):
        assert ca.size == cb.size
        np.testing.assert_allclose(ca.K, cb.K, atol=atol)
        np.testing.assert_allclose(ca.dist, cb.dist, atol=atol)
        np.testing.assert_allclose(ca.R_world_cam, cb.R_world_cam, atol=atol)
        np.testing.assert_allclose(ca.t_world_cam, cb.t_world_cam, atol=atol)


def test_opencv_round_trip(tmp_path):
    rig = make_rig()
    write_opencv(rig, tmp_path / "intri.yml", tmp_path / "extri.yml")
    text = (tmp_path / "extri.yml").read_text()
    assert text.startswith("%YAML:1.0") and "Rot_cam2: !!opencv-matrix" in text and "R_cam2" in text
    back = read_opencv(tmp_path / "intri.yml", tmp_path / "extri.yml", fps=25.0)
    assert_same(back, rig)
    assert back.layout.kind == "separate" and back.fps == 25.0


def test_opencv_extrinsics_convention(tmp_path):
    """extri.yml holds x_cam = Rot x_world + T: a world point projects the same through both."""
    rig = make_rig()
    write_opencv(rig, tmp_path / "intri.yml", tmp_path / "extri.yml")
    import cv2

    fs = cv2.FileStorage(str(tmp_path / "extri.yml"), cv2.FILE_STORAGE_READ)
    Rot, T = fs.getNode("Rot_cam1").mat(), fs.getNode("T_cam1").mat().ravel()
    rv = fs.getNode("R_cam1").mat().ravel()
    fs.release()
    p_world = np.array([0.3, -0.2, 1.1])
    np.testing.assert_allclose(Rot @ p_world + T, rig.cameras[0].world_to_cam(p_world[None])[0], atol=1e-12)
    np.testing.assert_allclose(cv2.Rodrigues(rv)[0], Rot, atol=1e-12)


EASYMOCAP_INTRI = """%YAML:1.0
---
names:
  - "01"
  - "02"
K_01: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [ 1000.0, 0.0, 511.5, 0.0, 1001.0, 383.5, 0.0, 0.0, 1.0 ]
dist_01: !!opencv-matrix
  rows: 1
  cols: 5
  dt: d
  data: [ -0.1, 0.01, 0.0, 0.0, 0.0 ]
K_02: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [ 900.0, 0.0, 511.5, 0.0, 900.0, 383.5, 0.0, 0.0, 1.0 ]
dist_02: !!opencv-matrix
  rows: 1
  cols: 5
  dt: d
  data: [ 0.0, 0.0, 0.0, 0.0, 0.0 ]
"""

EASYMOCAP_EXTRI = """%YAML:1.0
---
names:
  - "01"
  - "02"
R_01: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [ 0.0, 0.0, 0.0 ]
T_01: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [ 0.0, 0.0, 3.0 ]
R_02: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [ 0.0, 1.5707963267948966, 0.0 ]
T_02: !!opencv-matrix
  rows: 3
  cols: 1
  dt: d
  data: [ 0.0, 0.0, 3.0 ]
"""


def test_easymocap_files_with_rig_for_sizes(tmp_path):
    (tmp_path / "intri.yml").write_text(EASYMOCAP_INTRI)
    (tmp_path / "extri.yml").write_text(EASYMOCAP_EXTRI)
    with pytest.raises(ConfigError, match="intri.yml: 01: the file gives no image size"):
        read_opencv(tmp_path / "intri.yml", tmp_path / "extri.yml")
    sizes = Rig(30.0, Layout("quad", ("01", "02", None, None)),
                (Camera("01", (1024, 768), calibrated=False), Camera("02", (1024, 768), calibrated=False)))
    rig = read_opencv(tmp_path / "intri.yml", tmp_path / "extri.yml", rig=sizes)
    assert rig.layout.kind == "quad" and rig.names == ["01", "02"]
    c1, c2 = rig.cameras
    # only Rodrigues vectors (no Rot_): camera 1 at (0, 0, -3) looking along +z
    np.testing.assert_allclose(c1.t_world_cam, [0, 0, -3], atol=1e-12)
    np.testing.assert_allclose(c1.R_world_cam, np.eye(3), atol=1e-12)
    # camera 2: rotated 90 degrees about y; its centre is -R^T T
    np.testing.assert_allclose(c2.t_world_cam, [3, 0, 0], atol=1e-9)
    assert c1.fx == 1000.0 and c1.dist[0] == -0.1


def test_anipose_round_trip_and_units(tmp_path):
    rig = make_rig()
    write_anipose(rig, tmp_path / "calibration.toml")
    assert_same(read_anipose(tmp_path / "calibration.toml"), rig)
    # millimetres: translations are written in mm and read back in metres
    write_anipose(rig, tmp_path / "mm.toml", scale=0.001)
    text = (tmp_path / "mm.toml").read_text()
    assert "[cam_2]" in text and 'name = "cam3"' in text and "[metadata]" in text
    assert_same(read_anipose(tmp_path / "mm.toml", scale=0.001), rig, atol=1e-9)
    import tomllib

    d = tomllib.loads(text)
    assert d["cam_0"]["size"] == [640, 480]
    R = rig.cameras[0].R_world_cam.T
    np.testing.assert_allclose(d["cam_0"]["translation"], -R @ rig.cameras[0].t_world_cam * 1000, atol=1e-6)


def test_anipose_as_anipose_writes_it(tmp_path):
    """A file in the layout anipose itself writes (trailing commas, metadata table)."""
    (tmp_path / "c.toml").write_text(
        '[cam_0]\nname = "A"\nsize = [ 1440, 1080,]\n'
        'matrix = [ [ 1800.0, 0.0, 719.5,], [ 0.0, 1800.0, 539.5,], [ 0.0, 0.0, 1.0,],]\n'
        'distortions = [ -0.1, 0.0, 0.0, 0.0, 0.0,]\nrotation = [ 0.0, 0.0, 0.0,]\n'
        'translation = [ 0.0, 0.0, 2000.0,]\n\n[metadata]\nadjusted = true\nerror = 1.2\n')
    rig = read_anipose(tmp_path / "c.toml", scale=0.001)
    assert rig.names == ["A"] and rig.cameras[0].size == (1440, 1080)
    np.testing.assert_allclose(rig.cameras[0].t_world_cam, [0, 0, -2.0])


@pytest.mark.parametrize("body, where, what", [
    ('[cam_0]\nname = "A"\nsize = [10, 10]\n', "cam_0.matrix", "missing required key"),
    ('[cam_0]\nname = "A"\nsize = [10, 10]\nmatrix = [[1, 0, 5], [0, 1, 5]]\n', "cam_0.matrix", "expected 3x3"),
    ('[cam_0]\nname = "A"\nfisheye = true\n', "cam_0.fisheye", "not supported"),
    ('[metadata]\nadjusted = false\n', "", "no [cam_N] tables"),
    ('[cam_0\n', "", "malformed TOML"),
])
def test_anipose_errors(tmp_path, body, where, what):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError) as ei:
        read_anipose(path)
    msg = str(ei.value)
    assert msg.startswith(f"{path}: {where}" if where else f"{path}: "), msg
    assert what in msg


def test_rig_mismatch_errors(tmp_path):
    rig = make_rig()
    write_anipose(rig, tmp_path / "c.toml")
    other = Rig(30.0, Layout("separate"), tuple(Camera(n, (640, 480), calibrated=False)
                                                  for n in ("cam1", "cam2", "camX")))
    with pytest.raises(ConfigError, match="no camera camX in the file"):
        read_anipose(tmp_path / "c.toml", rig=other)
    small = Rig(30.0, Layout("separate"), tuple(Camera(n, (320, 240), calibrated=False) for n in rig.names))
    with pytest.raises(ConfigError, match="image size 640x480 differs from the rig's 320x240"):
        read_anipose(tmp_path / "c.toml", rig=small)
    uncal = Rig(30.0, Layout("separate"), (Camera("a", (10, 10), calibrated=False),))
    with pytest.raises(ConfigError, match="not calibrated"):
        dump_anipose(uncal)


def test_cli_export_import(tmp_path):
    rig = make_rig()
    write_rig(rig, tmp_path / "rig.yaml")
    r = CliRunner()
    res = r.invoke(main, ["-q", "cameras", "export", str(tmp_path / "rig.yaml"), "--format", "opencv",
                          "-o", str(tmp_path / "ocv")])
    assert res.exit_code == 0, res.output
    res = r.invoke(main, ["-q", "cameras", "import", str(tmp_path / "ocv" / "extri.yml"),
                          str(tmp_path / "ocv" / "intri.yml"), "--fps", "25", "-o", str(tmp_path / "back.yaml")])
    assert res.exit_code == 0, res.output
    assert_same(load_rig(tmp_path / "back.yaml"), rig, atol=1e-9)
    res = r.invoke(main, ["-q", "cameras", "export", str(tmp_path / "rig.yaml"), "--format", "anipose",
                          "--scale", "0.001", "-o", str(tmp_path / "c.toml")])
    assert res.exit_code == 0, res.output
    res = r.invoke(main, ["-q", "cameras", "import", str(tmp_path / "c.toml"), "--scale", "0.001",
                          "--rig", str(tmp_path / "rig.yaml"), "-o", str(tmp_path / "back2.yaml")])
    assert res.exit_code == 0, res.output
    assert_same(load_rig(tmp_path / "back2.yaml"), rig, atol=1e-9)
    # one-line errors with the exit code of a bad input file
    res = r.invoke(main, ["cameras", "import", str(tmp_path / "nothing.toml"), "-o", str(tmp_path / "x.yaml")])
    assert res.exit_code == 3
    assert "nothing.toml: file not found" in res.output and "Traceback" not in res.output
    res = r.invoke(main, ["cameras", "import", str(tmp_path / "a.txt"), "-o", str(tmp_path / "x.yaml")])
    assert res.exit_code == 3 and "give one calibration.toml" in res.output
