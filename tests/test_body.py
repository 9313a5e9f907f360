import numpy as np
import pytest

from mvtrack.body import load_body, parse_body, write_body
from mvtrack.errors import ConfigError

MINI = """\
name: mini
parts:
  abdomen:
    parent: null
    joint: [0.0, 0.0, 1.0]
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: box, extents: [0.2, 0.3, 0.2]}
  chest:
    parent: abdomen
    joint: [0.0, 0.0, 0.12]
    dof: [rx, ry, rz]
    shape: {kind: capsule, from: [0, 0, 0], to: [0, 0, 0.25], radius: 0.13}
    markers: {neck: [0, 0, 0.3]}
"""


def test_parse_mini_body():
    b = parse_body(MINI)
    assert b.names == ["abdomen", "chest"] and b.layout.n == 9
    assert b.parts[1].markers == {"neck": [0.0, 0.0, 0.3]}
    v = b.parts[1].vertices
    # capsule: rounded caps of 0.8 x radius beyond both ends, radius 0.13 around the axis
    assert v[:, 2].min() == pytest.approx(-0.8 * 0.13, abs=1e-9)
    assert v[:, 2].max() == pytest.approx(0.25 + 0.8 * 0.13, abs=1e-9)
    assert np.hypot(v[:, 0], v[:, 1]).max() == pytest.approx(0.13, abs=1e-9)
    import trimesh

    for p in b.parts:
        assert trimesh.Trimesh(p.vertices, p.faces).is_watertight


def test_default_body_meshes_closed(body):
    import trimesh

    for p in body.parts:
        m = trimesh.Trimesh(p.vertices, p.faces, process=False)
        assert m.is_watertight or all(s.is_watertight for s in m.split(only_watertight=False)), p.name


def test_body_roundtrip(body, tmp_path):
    write_body(body, tmp_path / "b" / "body.yaml")
    back = load_body(tmp_path / "b" / "body.yaml")
    assert back.names == body.names
    for a, b in zip(body.parts, back.parts):
        assert a.parent == b.parent and a.dof == b.dof and a.markers.keys() == b.markers.keys()
        np.testing.assert_allclose(a.joint, b.joint)
        assert len(a.faces) == len(b.faces)
        np.testing.assert_allclose(np.sort(a.vertices, axis=0), np.sort(b.vertices, axis=0), atol=1e-6)


def _swap(old, new):
    assert old in MINI
    return MINI.replace(old, new)


@pytest.mark.parametrize("text, message", [
    (_swap("    parent: abdomen", "    parent: null"), "body.yaml: parts.chest.parent: a second root"),
    (_swap("    parent: null", "    parent: chest"), "body.yaml: parts.abdomen.parent: parent 'chest' is listed after its child"),
    (_swap("    parent: abdomen", "    parent: chest"), "body.yaml: parts.chest.parent: a part cannot be its own parent"),
    (_swap("    parent: abdomen", "    parent: pelvis"), "body.yaml: parts.chest.parent: unknown parent part 'pelvis'"),
    (_swap("dof: [rx, ry, rz]", "dof: [tx, ry]"), "body.yaml: parts.chest.dof[0]: expected one of rx, ry, rz, got 'tx'"),
    (_swap("dof: [rx, ry, rz]", "dof: [rx, rx]"), "body.yaml: parts.chest.dof: a dof is listed twice"),
    (_swap("joint: [0.0, 0.0, 0.12]", "joint: [0.0, 0.12]"), "body.yaml: parts.chest.joint: expected 3, got 2"),
    (_swap("radius: 0.13", "radius: -0.13"), "body.yaml: parts.chest.shape.radius: expected a positive number"),
    (_swap("kind: capsule", "kind: cone"), "body.yaml: parts.chest.shape.kind: expected one of mesh, capsule"),
    (_swap("    markers:", "    marker:"), "body.yaml: parts.chest.marker: unknown key"),
    (_swap("kind: box, extents", "kind: mesh, path: nothere.ply, extents"), "body.yaml: parts.abdomen.shape.extents: unknown key"),
])
def test_bad_body_messages(text, message):
    with pytest.raises(ConfigError) as exc:
        parse_body(text)
    assert str(exc.value).startswith(message), str(exc.value)


def test_cycle_is_an_error():
    text = "name: x\nparts:\n  a: {parent: b, joint: [0,0,0], dof: [], shape: {kind: box, extents: [1,1,1]}}\n" \
           "  b: {parent: a, joint: [0,0,0], dof: [], shape: {kind: box, extents: [1,1,1]}}\n"
    with pytest.raises(ConfigError, match="parts.a.parent: parent 'b' is listed after its child"):
        parse_body(text)


def test_missing_mesh_file(tmp_path):
    p = tmp_path / "body.yaml"
    p.write_text(MINI.replace("{kind: box, extents: [0.2, 0.3, 0.2]}", "{kind: mesh, path: meshes/abd.ply}"))
    with pytest.raises(ConfigError, match=r"parts.abdomen.shape.path: mesh file not found"):
        load_body(p)
