"""target.yaml: the three kinds, their frames and geometry, every error naming its key."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack.errors import ConfigError
from mvtrack.targets import (CharucoTarget, ChessboardTarget, ObjectTarget, box_object, load_target,
                             mesh_object, parse_target, target_to_dict)


def test_chessboard_points_frame_and_symmetry():
    t = parse_target("kind: chessboard\ninner_corners: [9, 6]\nsquare: 0.04\n")
    assert isinstance(t, ChessboardTarget)
    assert t.inner_corners == (9, 6) and t.square == 0.04 and t.margin == 0.04
    p = t.points()
    assert p.shape == (54, 3)
    # origin at the first inner corner, x along a row, y along a column, z = 0
    np.testing.assert_allclose(p[0], [0, 0, 0])
    np.testing.assert_allclose(p[1], [0.04, 0, 0])
    np.testing.assert_allclose(p[9], [0, 0.04, 0])
    np.testing.assert_allclose(p[-1], [8 * 0.04, 5 * 0.04, 0])
    assert not t.symmetric  # 9 + 6 odd: a 180° turn shows the other colour at the origin
    assert parse_target("kind: chessboard\ninner_corners: [8, 6]\nsquare: 0.04\n").symmetric
    # the flip permutation maps every corner onto its 180°-turned partner
    perm = t.flip_permutation()
    c = p[:, :2].max(axis=0)
    np.testing.assert_allclose(p[perm][:, :2], c - p[:, :2])
    assert t.squares_extent() == pytest.approx((-0.04, -0.04, 0.36, 0.24))
    assert t.plate_extent() == pytest.approx((-0.08, -0.08, 0.40, 0.28))


def test_charuco_points_match_opencv_board():
    t = parse_target("kind: charuco\nsquares: [7, 5]\nsquare: 0.04\nmarker: 0.03\ndictionary: DICT_5X5_100\n")
    assert isinstance(t, CharucoTarget)
    assert t.inner_corners == (6, 4) and t.n_points == 24 and t.n_markers == 17
    cv_corners = np.array(t.cv_board().getChessboardCorners())
    # our frame is OpenCV's shifted by one square: origin at ChArUco corner 0
    np.testing.assert_allclose(t.points(), cv_corners - [0.04, 0.04, 0.0], atol=1e-7)


def test_box_object_geometry():
    t = parse_target("kind: object\nbox: [1.0, 0.8, 0.6]\n"
                     "colors: [[200,40,40],[40,170,60],[40,70,200],[210,190,40],[180,50,170],[40,170,180]]\n")
    assert isinstance(t, ObjectTarget) and t.box == (1.0, 0.8, 0.6)
    V = t.vertices
    # origin at the centre of the bottom face, z up
    np.testing.assert_allclose(V.min(axis=0), [-0.5, -0.4, 0.0])
    np.testing.assert_allclose(V.max(axis=0), [0.5, 0.4, 0.6])
    assert len(t.facets) == 6 and len(t.edges) == 12 and t.convex
    np.testing.assert_allclose(t.facet_normals, [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                                                 [0, 0, 1], [0, 0, -1]], atol=1e-12)
    centre = V.mean(axis=0)
    for f, loop in enumerate(t.facet_loops):
        P = V[list(loop)]
        # outward, and the loop runs counter-clockwise about the outward normal
        assert np.dot(t.facet_normals[f], P.mean(axis=0) - centre) > 0
        area = np.cross(P - P.mean(axis=0), np.roll(P, -1, axis=0) - P.mean(axis=0)).sum(axis=0)
        assert np.dot(area, t.facet_normals[f]) > 0
    # YAML colours are RGB, stored BGR
    assert t.facet_colors[0].tolist() == [40, 40, 200]
    # every ridge joins two different facets
    assert np.all(t.edge_facets[:, 0] != t.edge_facets[:, 1]) and np.all(t.edge_facets >= 0)


def test_mesh_object_merges_coplanar_triangles(tmp_path):
    import trimesh

    mesh = trimesh.creation.box(extents=(0.6, 0.4, 0.3))
    mesh.apply_translation([0, 0, 0.15])
    mesh.visual.face_colors = np.tile([255, 0, 0, 255], (len(mesh.faces), 1))
    path = tmp_path / "obj.ply"
    mesh.export(path)
    (tmp_path / "target.yaml").write_text("kind: object\nmesh: obj.ply\n")
    t = load_target(tmp_path / "target.yaml")
    assert len(t.facets) == 6, "the 12 triangles form 6 planar faces"
    assert len(t.edges) == 12, "diagonals inside a face are no ridges"
    assert all(len(lp) == 4 for lp in t.facet_loops) and t.convex
    assert t.facet_colors is not None and t.facet_colors[0].tolist() == [0, 0, 255]
    ref = box_object(0.6, 0.4, 0.3)
    np.testing.assert_allclose(np.sort(t.vertices, axis=0), np.sort(ref.vertices, axis=0), atol=1e-9)


def test_non_convex_mesh_is_flagged():
    # an L-shaped prism: two boxes side by side with a notch
    V = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], float)
    top = V + [0, 0, 1]
    verts = np.vstack([V, top])
    tris = []
    for a, b, c in [(0, 2, 1), (0, 3, 2), (0, 4, 3), (0, 5, 4)]:
        tris.append((a, b, c))
        tris.append((a + 6, b + 6, c + 6)[::-1])
    for i in range(6):
        j = (i + 1) % 6
        tris += [(i, j, j + 6), (i, j + 6, i + 6)]
    t = mesh_object(verts, np.array(tris))
    assert not t.convex
    assert len(t.facets) == 8 and len(t.edges) == 18


def test_round_trip_dict():
    for text in ("kind: chessboard\ninner_corners: [7, 4]\nsquare: 0.05\n",
                 "kind: charuco\nsquares: [5, 4]\nsquare: 0.05\nmarker: 0.035\ndictionary: DICT_4X4_50\n",
                 "kind: object\nbox: [0.5, 0.4, 0.3]\n"):
        import yaml

        t = parse_target(text)
        again = parse_target(yaml.safe_dump(target_to_dict(t)))
        assert target_to_dict(again) == target_to_dict(t)


@pytest.mark.parametrize("text, where, what", [
    ("kind: board\n", "kind", "expected one of"),
    ("kind: chessboard\ninner_corners: [9, 6]\n", "square", "missing required key"),
    ("kind: chessboard\ninner_corners: [9]\nsquare: 0.04\n", "inner_corners", "expected [cols, rows]"),
    ("kind: chessboard\ninner_corners: [2, 6]\nsquare: 0.04\n", "inner_corners[0]", ">= 3"),
    ("kind: chessboard\ninner_corners: [6, 6]\nsquare: 0.04\n", "inner_corners", "no defined orientation"),
    ("kind: chessboard\ninner_corners: [9, 6]\nsquare: -0.04\n", "square", "positive"),
    ("kind: chessboard\ninner_corners: [9, 6]\nsquare: 0.04\nmarker: 0.03\n", "marker", "not a key of kind chessboard"),
    ("kind: charuco\nsquares: [7, 5]\nsquare: 0.04\nmarker: 0.05\ndictionary: DICT_5X5_100\n", "marker",
     "must be smaller"),
    ("kind: charuco\nsquares: [7, 5]\nsquare: 0.04\nmarker: 0.03\ndictionary: DICT_9X9\n", "dictionary",
     "unknown ArUco dictionary"),
    ("kind: charuco\nsquares: [12, 10]\nsquare: 0.04\nmarker: 0.03\ndictionary: DICT_4X4_50\n", "dictionary",
     "holds 50 markers"),
    ("kind: object\n", "(top level)", "exactly one of mesh or box"),
    ("kind: object\nbox: [1, 0, 1]\n", "box", "positive"),
    ("kind: object\nbox: [1, 1, 1]\ncolors: [[1, 2, 3]]\n", "colors", "expected 6 colours"),
    ("kind: object\nbox: [1, 1, 1]\ncolors: [[1,2,3],[1,2,3],[1,2,3],[1,2,3],[1,2,3],[1,2,300]]\n",
     "colors[5]", "0..255"),
    ("kind: object\nmesh: nowhere.ply\n", "mesh", "not found"),
    ("squares: [7, 5]\n", "kind", "missing required key"),
])
def test_errors_name_the_key(text, where, what):
    with pytest.raises(ConfigError) as ei:
        parse_target(text, source="t.yaml", base_dir="/nonexistent")
    msg = str(ei.value)
    assert msg.startswith(f"t.yaml: {where}:"), msg
    assert what in msg
    assert "\n" not in msg


def test_load_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_target(tmp_path / "none.yaml")
