import numpy as np
import pytest

from mvtrack.errors import ConfigError
from mvtrack.rig import dump_rig, load_rig, parse_rig, write_rig

GOOD = """\
fps: 30.0
layout:
  kind: quad
  tiles: [cam1, cam2, cam3, cam4]
cameras:
  cam1:
    size: [320, 240]
    K: [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]
    dist: [0, 0, 0, 0, 0]
    R_world_cam: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    t_world_cam: [0.0, -4.0, 1.2]
  cam2:
    size: [320, 240]
    K: [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]
    R_world_cam: [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
    t_world_cam: [-4.0, 0.0, 1.2]
  cam3:
    size: [320, 240]
    K: [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]
    R_world_cam: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    t_world_cam: [0.0, 4.0, 1.2]
  cam4:
    size: [320, 240]
    K: [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]
    dist: [-0.1, 0.01, 0.001, 0.0, 0.0]
    R_world_cam: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    t_world_cam: [4.0, 0.0, 1.2]
"""


def test_load_good_rig():
    rig = parse_rig(GOOD)
    assert rig.fps == 30.0
    assert rig.names == ["cam1", "cam2", "cam3", "cam4"]
    assert rig.layout.kind == "quad" and rig.layout.tiles == ("cam1", "cam2", "cam3", "cam4")
    c = rig.camera("cam4")
    assert c.size == (320, 240) and c.fx == 300.0
    np.testing.assert_allclose(c.dist, [-0.1, 0.01, 0.001, 0, 0])
    np.testing.assert_allclose(c.t_world_cam, [4.0, 0, 1.2])


def test_rig_roundtrip(tmp_path):
    rig = parse_rig(GOOD)
    write_rig(rig, tmp_path / "out" / "rig.yaml")
    back = load_rig(tmp_path / "out" / "rig.yaml")
    assert back.names == rig.names and back.layout == rig.layout and back.fps == rig.fps
    for a, b in zip(rig.cameras, back.cameras):
        for k in ("K", "dist", "R_world_cam", "t_world_cam"):
            np.testing.assert_allclose(getattr(a, k), getattr(b, k), atol=1e-12)
    assert list(tmp_path.joinpath("out").iterdir()) == [tmp_path / "out" / "rig.yaml"]  # no temp files left


def test_uncalibrated_rig_for_calibrate():
    text = "fps: 25\nlayout: {kind: separate}\ncameras:\n  a: {size: [640, 480]}\n  b: {size: [640, 480]}\n"
    rig = parse_rig(text, require_calibration=False)
    assert not rig.calibrated and rig.names == ["a", "b"]
    with pytest.raises(ConfigError, match=r"rig.yaml: cameras.a.K: missing required key"):
        parse_rig(text)
    assert "K" not in dump_rig(rig)


def _bad(old, new, count=1):
    assert old in GOOD
    return GOOD.replace(old, new, count)


@pytest.mark.parametrize("text, message", [
    (_bad("  cam2:\n    size: [320, 240]\n    K: [[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]]",
          "  cam2:\n    size: [320, 240]\n    K: [[300.0, 0.0], [0.0, 300.0], [0.0, 0.0]]"),
     "rig.yaml: cameras.cam2.K: expected 3x3, got 3x2"),
    (_bad("fps: 30.0", "fps: 30.0\nfpss: 2"), "rig.yaml: fpss: unknown key"),
    (_bad("    dist: [0, 0, 0, 0, 0]", "    distortion: [0, 0, 0, 0, 0]"), "rig.yaml: cameras.cam1.distortion: unknown key"),
    (_bad("fps: 30.0", "fps: -3"), "rig.yaml: fps: expected a positive number, got -3.0"),
    (_bad("fps: 30.0", "fps: .nan"), "rig.yaml: fps: expected a finite number"),
    (_bad("t_world_cam: [0.0, -4.0, 1.2]", "t_world_cam: [0.0, .inf, 1.2]"), "rig.yaml: cameras.cam1.t_world_cam: expected finite numbers"),
    (_bad("R_world_cam: [[0, 0, 1], [1, 0, 0], [0, 1, 0]]", "R_world_cam: [[0, 0, 2], [1, 0, 0], [0, 1, 0]]"),
     "rig.yaml: cameras.cam2.R_world_cam: not a rotation matrix"),
    (_bad("R_world_cam: [[0, 0, 1], [1, 0, 0], [0, 1, 0]]", "R_world_cam: [[0, 0, -1], [1, 0, 0], [0, 1, 0]]"),
     "rig.yaml: cameras.cam2.R_world_cam: not a rotation matrix (determinant -1"),
    (_bad("tiles: [cam1, cam2, cam3, cam4]", "tiles: [cam1, cam2, cam3]"), "rig.yaml: layout.tiles: expected 4 tiles, got 3"),
    (_bad("tiles: [cam1, cam2, cam3, cam4]", "tiles: [cam1, cam2, cam3, cam9]"), "rig.yaml: layout.tiles[3]: expected one of cam1, cam2, cam3, cam4, got 'cam9'"),
    (_bad("kind: quad", "kind: triple"), "rig.yaml: layout.kind: expected one of quad, separate, got 'triple'"),
    (_bad("  cam1:\n    size: [320, 240]", "  cam1:\n    size: [640, 480]"), "rig.yaml: cameras: quad tiles must share one size"),
    (_bad("size: [320, 240]", "size: [320]"), "rig.yaml: cameras.cam1.size: expected [width, height], got 1 entries"),
    (_bad("    t_world_cam: [0.0, -4.0, 1.2]\n", ""), "rig.yaml: cameras.cam1.t_world_cam: missing required key"),
    ("fps: [1, 2\n", "rig.yaml: malformed YAML: line 2"),
    ("- 1\n- 2\n", "rig.yaml: (top level): expected a mapping, got list"),
])
def test_bad_rig_messages(text, message):
    with pytest.raises(ConfigError) as exc:
        parse_rig(text)
    assert str(exc.value).startswith(message)
    assert "\n" not in str(exc.value)


def test_missing_rig_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_rig(tmp_path / "nope.yaml")


def test_written_files_get_normal_permissions(tmp_path):
    """Atomic writes go through mkstemp (0600); the result must respect the umask like open()."""
    import os

    write_rig(parse_rig(GOOD), tmp_path / "rig.yaml")
    (tmp_path / "plain.txt").write_text("x")
    assert os.stat(tmp_path / "rig.yaml").st_mode & 0o777 == os.stat(tmp_path / "plain.txt").st_mode & 0o777
