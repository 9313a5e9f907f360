"""Overlay: the model's colours where the renderer says the parts are, distortion, the command."""

from __future__ import annotations

import os

import cv2
import numpy as np
from click.testing import CliRunner
from conftest import ring_cameras

from mvtrack.body import default_body_path
from mvtrack.cli import main
from mvtrack.kinematics import apply_increment, forward_kinematics, rest_pose
from mvtrack.overlay import Overlay, OverlayStyle, compose, mosaic_size, outline_mask, part_colors
from mvtrack.posefile import PoseFrame, write_poses
from mvtrack.render import Renderer
from mvtrack.rig import Layout, Rig, write_rig
from mvtrack.video import VideoSink, open_video

GREY = 100
SIZE = (160, 120)


def some_pose(body, seed=3):
    rng = np.random.default_rng(seed)
    delta = rng.normal(0.0, 0.15, body.layout.n)
    delta[:3] = 0.0
    return forward_kinematics(body, apply_increment(body, rest_pose(body), delta))


def grey_views(cams):
    return [np.full((c.height, c.width, 3), GREY, np.uint8) for c in cams]


def test_part_colors_distinct():
    c = part_colors(12)
    assert c.shape == (12, 3) and c.dtype == np.uint8
    assert len({tuple(x) for x in c}) == 12


def test_overlay_colours_where_the_renderer_puts_parts(body):
    cams = ring_cameras(size=SIZE, f=150.0)
    T = some_pose(body)
    style = OverlayStyle(alpha=0.5)
    ov = Overlay(body, cams, style=style)
    out = ov.draw(grey_views(cams), T)
    ref = Renderer(body, cams)
    colors = part_colors(len(body.parts)).astype(float)
    for i, img in enumerate(out):
        labels, _ = ref.render(T, i)
        assert (labels > 0).sum() > 300
        edge = outline_mask(labels)
        inner = (labels > 0) & ~edge
        exp = np.rint(GREY * 0.5 + colors[labels[inner] - 1] * 0.5)
        np.testing.assert_array_equal(img[inner], exp)
        np.testing.assert_array_equal(img[edge], colors[labels[edge] - 1])
        np.testing.assert_array_equal(img[labels == 0], GREY)   # background untouched
        # every visible part shows up in its own colour
        for j in np.unique(labels[inner]):
            assert (img[labels == j] != GREY).any()
    # no pose: the views as they are
    same = ov.draw(grey_views(cams), None)
    assert all((v == GREY).all() for v in same)


def _fillpoly_silhouette(body, cam, T):
    """Independent silhouette: every mesh triangle projected with distortion, filled (cv2.fillPoly)."""
    mask = np.zeros((cam.height, cam.width), np.uint8)
    for j, part in enumerate(body.parts):
        p_world = part.vertices @ T[j, :3, :3].T + T[j, :3, 3]
        uv, _ = cam.project(p_world)
        tris = np.rint(uv[part.faces] * 16).astype(np.int32)   # 4 fractional bits
        cv2.fillPoly(mask, list(tris), 1, lineType=cv2.LINE_8, shift=4)
    return mask > 0


def _agreement(mask, truth):
    """(precision, recall) of ``mask`` against ``truth`` up to one pixel of boundary:
    the share of mask pixels within 1 px of the truth, and of the truth's
    interior (eroded by 1 px) that the mask covers."""
    k = np.ones((3, 3), np.uint8)
    near = cv2.dilate(truth.astype(np.uint8), k) > 0
    core = cv2.erode(truth.astype(np.uint8), k) > 0
    return (mask & near).sum() / mask.sum(), (mask & core).sum() / core.sum()


def test_overlay_follows_lens_distortion(body):
    dist = np.array([-0.35, 0.12, 0.0, 0.0, 0.0])
    # cameras aimed beside the subject: it is seen off-centre, where distortion moves it most
    cams = ring_cameras(n=2, radius=2.5, size=(320, 240), f=170.0, dist=dist, target=(0.0, 0.6, 1.0))
    T = some_pose(body)
    ov = Overlay(body, cams)
    pinhole = Renderer(body, cams)
    for i, cam in enumerate(cams):
        truth = _fillpoly_silhouette(body, cam, T)
        precision, recall = _agreement(ov.labels(T, i) > 0, truth)
        assert precision > 0.99 and recall > 0.98
        # the pinhole render, not warped, is off by pixels: the test can tell
        precision, recall = _agreement(pinhole.render(T, i)[0] > 0, truth)
        assert precision < 0.97 and recall < 0.97


def test_compose_quad_layout_and_text(body):
    cams = ring_cameras(n=3, size=SIZE)
    rig = Rig(fps=25.0, layout=Layout("quad", ("cam2", None, "cam3", "cam1")), cameras=tuple(cams))
    views = [np.full((SIZE[1], SIZE[0], 3), 40 * (k + 1), np.uint8) for k in range(3)]
    img = compose(rig, views, 7, "lost", OverlayStyle(camera_names=False))
    w, h = SIZE
    assert img.shape == (2 * h, 2 * w, 3) and mosaic_size(rig) == (2 * w, 2 * h)
    assert (img[h + 40, 40] == 120).all()          # bottom-left: cam3
    assert (img[h + 40, w + 40] == 40).all()       # bottom-right: cam1
    assert (img[h - 10, w + 40] == 0).all()        # top-right: unused
    # the frame/status text is drawn in the top-left corner (red for a bad status)
    corner = img[:30, :120]
    assert (corner[..., 2] > 200).any() and not (img[:30, :120] == 80).all()


def test_overlay_command(tmp_path, body):
    cams = ring_cameras(size=SIZE, f=150.0)
    rig = Rig(fps=25.0, layout=Layout("quad", tuple(c.name for c in cams)), cameras=tuple(cams))
    write_rig(rig, tmp_path / "rig.yaml")
    video = str(tmp_path / "video.avi")
    with VideoSink(rig, video) as sink:
        for i in range(6):
            sink.write(grey_views(cams))
    Ts = {i: some_pose(body, seed=i) for i in (1, 2, 4)}     # frame 3 has no pose
    frames = [PoseFrame.from_T(i, i / 25.0, "lost" if i == 2 else "ok", body, T) for i, T in Ts.items()]
    write_poses(frames, tmp_path / "poses.jsonl")
    out = str(tmp_path / "overlay.mkv")
    pngs = tmp_path / "pngs"
    r = CliRunner().invoke(main, ["-q", "overlay", str(tmp_path / "rig.yaml"), video, str(tmp_path / "poses.jsonl"),
                                  "--body", default_body_path(), "-o", out, "--every", "2",
                                  "--png-dir", str(pngs)])
    assert r.exit_code == 0, r.output
    assert sorted(os.listdir(pngs)) == ["overlay_000001.png", "overlay_000003.png"]
    # the overlay video spans the poses' frames 1..4, in the quad arrangement
    ov_rig = Rig(fps=25.0, layout=Layout("quad", ("a", "b", "c", "d")),
                 cameras=tuple(c.replace(name=n) for c, n in zip(cams, "abcd")))
    got = list(open_video(ov_rig, out))
    assert len(got) == 4
    ref = Renderer(body, cams)
    colors = part_colors(len(body.parts)).astype(float)
    for k, frame in zip(range(4), (1, 2, 3, 4)):
        for i in range(4):
            view = got[k][i]
            if frame == 3:
                assert (view[20:-20] == GREY).all()   # no pose: video unchanged (but for the text)
                continue
            labels, _ = ref.render(Ts[frame], i)
            inner = (labels > 0) & ~outline_mask(labels)
            inner[:20] = inner[-20:] = False                 # text rows
            exp = np.rint(GREY * 0.55 + colors[labels[inner] - 1] * 0.45)
            np.testing.assert_allclose(view[inner], exp, atol=1)  # FFV1: lossless
    png = cv2.imread(str(pngs / "overlay_000001.png"))
    assert png.shape == (2 * SIZE[1], 2 * SIZE[0], 3)


def test_overlay_command_needs_an_output(tmp_path):
    r = CliRunner().invoke(main, ["overlay", "rig.yaml", "v.avi", "p.jsonl", "--body", default_body_path()])
    assert r.exit_code == 2 and "give -o VIDEO, --png-dir DIR, or both" in r.output
