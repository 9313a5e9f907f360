"""The body's cast shadow on the floor (mvtrack.shadows) and simulate --shadow."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from mvtrack import motions as M
from mvtrack import simulate as S
from mvtrack import shadows as SH
from mvtrack.body import load_default_body
from mvtrack.camera import Camera, look_at
from mvtrack.cli import main
from mvtrack.errors import InputError
from mvtrack.kinematics import forward_kinematics

SIZE = (120, 90)


def _down_camera(height=3.0, f=60.0):
    """A camera at (0, 0, height) looking straight down (image x along world x)."""
    w, h = SIZE
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    R = look_at([0.0, 0.0, height], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    return Camera("down", SIZE, K, np.zeros(5), R, np.array([0.0, 0.0, height]))


def _slab(a, t):
    box = trimesh.creation.box(extents=(a, a, t))
    return np.asarray(box.vertices, float), np.asarray(box.faces, np.int64)


def test_floor_map_meets_the_floor_where_the_ray_does():
    cam = _down_camera(height=3.0, f=60.0)
    fx, fy = SH.floor_map(cam, half=6.0)
    w, h = SIZE
    K = cam.K
    rng = np.random.default_rng(0)
    u, v = rng.integers(0, w, 20), rng.integers(0, h, 20)
    # each pixel's world point on z = 0 projects back onto that pixel
    p = np.stack([fx[v, u], fy[v, u], np.zeros(20)], axis=1)
    uv, z = cam.project(p)
    np.testing.assert_allclose(uv, np.stack([u, v], axis=1), atol=1e-9)
    np.testing.assert_allclose(z, 3.0)
    cx, cy = K[0, 2], K[1, 2]
    assert abs(fx[int(cy), int(cx)]) < 3.0 / 60.0 and abs(fy[int(cy), int(cx)]) < 3.0 / 60.0
    # a floor narrower than the view: its far pixels see walls
    fx2, _ = SH.floor_map(cam, half=1.0)
    inside = (np.abs(fx) <= 1.0) & (np.abs(fy) <= 1.0)
    assert np.all(fx2[~inside] == SH.OFF_FLOOR) and np.all(fx2[inside] == fx[inside])


def test_floor_map_of_a_camera_looking_up_sees_no_floor():
    K = np.array([[60.0, 0, 59.5], [0, 60.0, 44.5], [0, 0, 1]])
    cam = Camera("up", SIZE, K, np.zeros(5), look_at([0, 0, 1.0], [0, 0, 5.0], up=(0, 1.0, 0)),
                 np.array([0, 0, 1.0]))
    fx, fy = SH.floor_map(cam, half=6.0)
    assert np.all(fx == SH.OFF_FLOOR) and np.all(fy == SH.OFF_FLOOR)


@pytest.mark.parametrize("light", [(0.0, 0.0, 1.0), (0.35, 0.25, 1.0), (-0.6, 0.2, 1.0)])
def test_coverage_is_the_slabs_projection_along_the_light(light):
    a, t, z = 0.3, 0.15, 0.8
    v, f = _slab(a, t)
    shadow = SH.FloorShadow([v], [f], [_down_camera()], half=6.0, light=light)
    T = np.eye(4)[None].copy()
    T[0, :3, 3] = [0.2, -0.1, z]
    cov, origin = shadow.coverage(T)
    l = np.asarray(light, float)
    s = l[:2] / l[2]
    # the area of an axis-aligned box's shadow: the top face and the two sides the light grazes
    area = a * a + a * t * (abs(s[0]) + abs(s[1]))
    # the fill takes the cells its edges touch: up to one cell round the perimeter (< 4 (a + t))
    assert cov.sum() * SH.GRID_M ** 2 == pytest.approx(area, abs=4 * (a + t) * SH.GRID_M)
    iy, ix = np.mgrid[:cov.shape[0], :cov.shape[1]]
    centre = origin + SH.GRID_M * np.array([(cov * ix).sum(), (cov * iy).sum()]) / cov.sum()
    np.testing.assert_allclose(centre, np.array([0.2, -0.1]) - z * s, atol=2 * SH.GRID_M)
    assert cov.max() == pytest.approx(1.0, abs=1e-3)  # the core is fully shadowed


def test_factors_darken_the_core_by_the_strength_and_nothing_far_away():
    a, z = 0.6, 0.5
    v, f = _slab(a, 0.02)
    cam = _down_camera(height=3.0, f=60.0)
    shadow = SH.FloorShadow([v], [f], [cam], half=6.0, light=(0.0, 0.0, 1.0))
    T = np.eye(4)[None].copy()
    T[0, :3, 3] = [0.0, 0.0, z]
    fac = shadow.factors(0, shadow.coverage(T), 0.4)
    fx, fy = SH.floor_map(cam, 6.0)
    core = (np.abs(fx) < a / 2 - 3 * SH.SOFTNESS_M) & (np.abs(fy) < a / 2 - 3 * SH.SOFTNESS_M)
    far = (np.abs(fx) > a / 2 + 3 * SH.SOFTNESS_M) | (np.abs(fy) > a / 2 + 3 * SH.SOFTNESS_M)
    assert core.sum() > 50 and far.sum() > 50
    np.testing.assert_allclose(fac[core], 0.6, atol=1e-3)
    np.testing.assert_allclose(fac[far], 1.0, atol=1e-3)
    assert np.all((fac >= 0.6 - 1e-6) & (fac <= 1.0 + 1e-6))


def test_bad_shadow_arguments_are_named():
    v, f = _slab(0.3, 0.05)
    cam = _down_camera()
    with pytest.raises(InputError, match=r"shadow: the light must shine from above \(direction z >= 0.1\), "
                                         r"got -0.707"):
        SH.FloorShadow([v], [f], [cam], 6.0, light=(1.0, 0.0, -1.0))
    with pytest.raises(InputError, match=r"shadow: expected one face array per part, got 1 vertex arrays "
                                         r"and 2 face arrays"):
        SH.FloorShadow([v], [f, f], [cam], 6.0)
    shadow = SH.FloorShadow([v], [f], [cam], 6.0)
    with pytest.raises(InputError, match=r"shadow: expected T_world_part of shape \(1, 4, 4\), got \(2, 4, 4\)"):
        shadow.coverage(np.tile(np.eye(4), (2, 1, 1)))


@pytest.fixture(scope="module")
def body():
    return load_default_body()


def test_scene_shadow_darkens_only_the_floor_round_the_feet(body):
    rig = S.ring_rig(4, size=(160, 120))
    pose = M.kick(body, 10, 60.0, np.random.default_rng(0))[5]
    T = forward_kinematics(body, pose)
    plain = S.Scene(body, rig.cameras, S.Appearance(), np.random.default_rng(3))
    dark = S.Scene(body, rig.cameras, S.Appearance(shadow=0.43), np.random.default_rng(3))
    feet = T[[body.index[n] for n in ("shin_r", "shin_l")], :3, 3]
    for i, cam in enumerate(rig.cameras):
        a, lab_a = plain.shade(i, T)
        b, lab_b = dark.shade(i, T)
        np.testing.assert_array_equal(lab_a, lab_b)
        body_px = lab_a > 0
        np.testing.assert_array_equal(a[body_px], b[body_px])  # the subject is lit as before
        ratio = (b.sum(axis=2) + 1e-9) / (a.sum(axis=2) + 1e-9)
        shaded = (ratio < 0.999) & ~body_px
        assert shaded.sum() > 30, cam.name
        assert ratio[~body_px].min() == pytest.approx(0.57, abs=0.01)   # the core: 1 - 0.43
        assert np.all(ratio[~body_px] <= 1.0 + 1e-9)
        # the shadow lies on the floor near the feet, not on the walls
        fx, fy = SH.floor_map(cam, plain.room.half)
        assert np.all(fx[shaded] != SH.OFF_FLOOR)
        d = np.min(np.hypot(fx[shaded][:, None] - feet[:, 0], fy[shaded][:, None] - feet[:, 1]), axis=1)
        assert np.median(d) < 0.8


def test_scene_rejects_bad_shadows(body):
    rig = S.ring_rig(1, size=SIZE)
    with pytest.raises(InputError, match=r"shadow: expected a strength in \[0, 1\), got 1.5"):
        S.Scene(body, rig.cameras, S.Appearance(shadow=1.5), np.random.default_rng(0))
    with pytest.raises(InputError, match=r"shadow: cast shadows are drawn by the numpy renderer only"):
        S.Scene(body, rig.cameras, S.Appearance(shadow=0.3), np.random.default_rng(0), renderer="pyrender")


def test_simulate_cli_rejects_a_full_shadow(tmp_path):
    res = CliRunner().invoke(main, ["simulate", "-o", str(tmp_path / "x"), "--shadow", "1"])
    assert res.exit_code == 2
    assert "Invalid value for '--shadow'" in res.output and "Traceback" not in res.output
