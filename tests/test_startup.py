"""Start-up of ``mvtrack track``: the mesh cache (bit-identical meshes, no trimesh on a warm start,
damaged or unwritable caches fall back to building) and the background's frame sampling (the
frames a seek to each sample reads, on FFV1 and MJPG)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from mvtrack import body as body_mod
from mvtrack.foreground import _read_split, backgrounds_from_video
from mvtrack.body import default_body_path, load_body, parse_body, write_body
from mvtrack.errors import VideoError
from mvtrack.render import _meshes_are_closed
from mvtrack.silhouette import background_from_frames, sample_indices
from mvtrack.video import open_video, read_frames_at

from test_video import make_rig, write_quad

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: every primitive kind, a part of two shapes, a scaled tapered cylinder
MIXED = """
name: mixed
parts:
  pelvis:
    parent: null
    joint: [0, 0, 1]
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: tapered_cylinder, from: [0, 0, -0.02], to: [0, 0, 0.13], radius_from: 0.135, radius_to: 0.14, scale: [0.72, 1.0]}
  chest:
    parent: pelvis
    joint: [0, 0, 0.13]
    dof: [rx, ry, rz]
    shape:
      - {kind: capsule, from: [0, 0, 0.0], to: [0, 0, 0.06], radius: 0.055}
      - {kind: ellipsoid, center: [0.01, 0, 0.17], radii: [0.10, 0.082, 0.12]}
  box:
    parent: chest
    joint: [0.1, 0, 0.2]
    dof: [rx]
    shape: {kind: box, extents: [0.1, 0.2, 0.3], center: [0.0, 0.05, 0.0]}
"""


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv(body_mod.ENV_CACHE, str(folder))
    return folder


def _off(monkeypatch):
    monkeypatch.setenv(body_mod.ENV_CACHE, "off")


def _same_parts(a, b):
    assert [p.name for p in a.parts] == [p.name for p in b.parts]
    for p, q in zip(a.parts, b.parts):
        assert p.vertices.dtype == q.vertices.dtype == np.float64
        assert p.faces.dtype == q.faces.dtype == np.int64
        assert p.vertices.shape == q.vertices.shape and p.faces.shape == q.faces.shape
        assert p.vertices.tobytes() == q.vertices.tobytes()   # bit for bit
        assert p.faces.tobytes() == q.faces.tobytes()
        assert p.vertices.flags.c_contiguous and p.faces.flags.c_contiguous


# ---- the mesh cache --------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["default", "mixed", "mesh files"])
def test_cached_meshes_are_the_built_ones(cache, monkeypatch, tmp_path, which):
    _off(monkeypatch)
    if which == "default":
        load = lambda: load_body(default_body_path())  # noqa: E731
    elif which == "mixed":
        load = lambda: parse_body(MIXED)  # noqa: E731
    else:
        write_body(parse_body(MIXED), tmp_path / "files" / "body.yaml")
        load = lambda: load_body(tmp_path / "files" / "body.yaml")  # noqa: E731
    built = load()
    assert not (cache.exists() and os.listdir(cache))   # off: nothing written
    monkeypatch.setenv(body_mod.ENV_CACHE, str(cache))
    cold = load()                                        # builds and stores
    assert any(n.startswith("mesh-") for n in os.listdir(cache))
    warm = load()                                        # from the cache
    _same_parts(built, cold)
    _same_parts(built, warm)


def test_warm_start_does_not_import_trimesh(cache):
    code = ("import sys; from mvtrack.body import load_default_body; from mvtrack.render import "
            "_meshes_are_closed; b = load_default_body(); c = _meshes_are_closed(b); "
            "print(int(c), int('trimesh' in sys.modules))")
    env = dict(os.environ, PYTHONPATH=ROOT)
    runs = [subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, check=True, capture_output=True,
                           text=True).stdout.split() for _ in range(2)]
    assert runs[0] == ["1", "1"]   # cold: trimesh built the meshes and checked them
    assert runs[1] == ["1", "0"]   # warm: neither


def test_damaged_cache_entries_fall_back_to_building(cache, monkeypatch):
    _off(monkeypatch)
    built = parse_body(MIXED)
    monkeypatch.setenv(body_mod.ENV_CACHE, str(cache))
    parse_body(MIXED)
    names = sorted(n for n in os.listdir(cache) if n.startswith("mesh-"))
    assert len(names) == 3
    (cache / names[0]).write_bytes(b"not an npz")
    (cache / names[1]).write_bytes((cache / names[1]).read_bytes()[:100])   # truncated
    with open(cache / names[2], "wb") as fh:   # a valid npz, faces out of range
        np.savez(fh, vertices=np.zeros((3, 3)), faces=np.array([[0, 1, 5]]))
    _same_parts(built, parse_body(MIXED))
    _same_parts(built, parse_body(MIXED))   # rewritten by the fallback


def test_unwritable_cache_still_loads(tmp_path, monkeypatch):
    blocker = tmp_path / "a file"
    blocker.write_text("x")
    monkeypatch.setenv(body_mod.ENV_CACHE, str(blocker / "cache"))   # cannot be created
    b = parse_body(MIXED)
    _off(monkeypatch)
    _same_parts(parse_body(MIXED), b)


def test_cache_key_follows_the_description(cache):
    parse_body(MIXED)
    n = len(os.listdir(cache))
    parse_body(MIXED.replace("radius: 0.055", "radius: 0.056"))
    assert len(os.listdir(cache)) == n + 1


def test_mesh_file_edit_is_not_served_stale(cache, tmp_path):
    folder = tmp_path / "files"
    write_body(parse_body(MIXED), folder / "body.yaml")
    a = load_body(folder / "body.yaml")
    write_body(parse_body(MIXED).scaled(1.5), folder / "body.yaml")   # same file names, new geometry
    b = load_body(folder / "body.yaml")
    assert not np.allclose(a.parts[0].vertices, b.parts[0].vertices)
    np.testing.assert_allclose(b.parts[0].vertices, 1.5 * a.parts[0].vertices, atol=1e-8)


def test_closedness_cached_equals_trimesh(cache, monkeypatch):
    import trimesh

    mixed = parse_body(MIXED)
    default = load_body(default_body_path())
    # an open mesh: one face less
    from dataclasses import replace

    p0 = mixed.parts[0]
    opened = replace(mixed, parts=(replace(p0, faces=p0.faces[1:]),) + mixed.parts[1:])
    for b in (mixed, default, opened):
        want = all(trimesh.Trimesh(p.vertices, p.faces, process=False).is_volume for p in b.parts)
        assert _meshes_are_closed(b) == want   # cold
        assert _meshes_are_closed(b) == want   # warm
    assert _meshes_are_closed(opened) is False
    _off(monkeypatch)
    assert _meshes_are_closed(opened) is False and _meshes_are_closed(mixed) is True


# ---- the background's samples ----------------------------------------------------------------
def _seek_frames(rig, path, indices):
    """The method before: one capture per sample, opened at it (seek), a failed one skipped."""
    out = []
    for i in indices:
        try:
            with open_video(rig, path, start=i, max_frames=1) as one:
                out.extend((i, v) for v in one)
        except VideoError:
            continue
    return out


def _equal(a, b):
    assert [i for i, _ in a] == [i for i, _ in b]
    for (_, va), (_, vb) in zip(a, b):
        assert len(va) == len(vb)
        for x, y in zip(va, vb):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)


@pytest.fixture(scope="module", params=["ffv1", "mjpg"])
def video(request, tmp_path_factory):
    rig = make_rig()
    path = str(tmp_path_factory.mktemp("v") / f"quad_{request.param}.avi")
    write_quad(path, rig, 90, codec=request.param)
    return rig, path


@pytest.mark.parametrize("indices,max_gap", [
    (sample_indices(90, 15), 32),            # the background's samples, decoded forward
    (sample_indices(90, 15), 0),             # every one by a seek
    ([0, 1, 2, 40, 41, 77, 89], 8),          # forward and seeks mixed
    ([3, 30, 60, 89], 100),                  # long forward skips
    ([5, 88, 89, 90, 95], 32),               # past the end: left out
])
def test_read_frames_at_equals_seeking(video, indices, max_gap):
    rig, path = video
    got = read_frames_at(rig, path, indices, max_gap=max_gap)
    _equal(got, _seek_frames(rig, path, indices))
    assert [i for i, _ in got] == [i for i in indices if i < 90]


def test_read_frames_at_stop_and_order(video):
    rig, path = video
    stop = threading.Event()
    stop.set()
    assert read_frames_at(rig, path, [0, 10], stop=stop) == []
    with pytest.raises(ValueError, match="increasing"):
        read_frames_at(rig, path, [10, 5])


@pytest.mark.parametrize("parts", [1, 2, 3])
def test_split_reading_equals_seeking(video, parts):
    """The background's samples read in runs on parallel captures: the same frames, in order."""
    rig, path = video
    indices = sample_indices(90, 15) + [95]                   # one past the end: left out
    got = _read_split(rig, [path], indices, parts=parts)
    _equal(got, _seek_frames(rig, path, indices))
    assert [i for i, _ in got] == [i for i in indices if i < 90]


def test_backgrounds_from_video_equal_the_seeking_method(video):
    rig, path = video
    got = backgrounds_from_video(rig, [path], n_samples=15)   # 90 frames > 2 x 15: sampled
    frames = [v for _, v in _seek_frames(rig, path, sample_indices(90, 15))]
    want = [background_from_frames([f[c] for f in frames]) for c in range(len(rig.cameras))]
    for g, w in zip(got, want):
        assert np.array_equal(g.mean, w.mean) and np.array_equal(g.sigma, w.sigma)
    stop = threading.Event()
    stop.set()
    assert backgrounds_from_video(rig, [path], n_samples=15, stop=stop) == []


def test_read_frames_at_truncated_video(tmp_path):
    """A video that ends before its header's count: the frames past the end are left out, as the
    seeks leave them out."""
    rig = make_rig()
    path = str(tmp_path / "quad.avi")
    write_quad(path, rig, 60, codec="mjpg")
    data = open(path, "rb").read()
    cut = str(tmp_path / "cut.avi")
    with open(cut, "wb") as fh:
        fh.write(data[: int(len(data) * 0.6)])
    try:
        open_video(rig, cut).close()
    except VideoError:
        pytest.skip("OpenCV does not open the truncated file")
    idx = sample_indices(60, 15)
    _equal(read_frames_at(rig, cut, idx), _seek_frames(rig, cut, idx))


def test_background_job_result_and_cancel(video):
    from mvtrack.cli.track import _background_job

    rig, path = video
    want = backgrounds_from_video(rig, [path])
    got = _background_job(rig, [path], ()).result()
    for g, w in zip(got, want):
        assert np.array_equal(g.mean, w.mean) and np.array_equal(g.sigma, w.sigma)
    job = _background_job(rig, [path], ())
    job.cancel()
    res = job.result()
    assert res == [] or len(res) == len(want)   # stopped early (or done before the stop)
