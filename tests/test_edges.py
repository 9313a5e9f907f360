"""The edge term of the tracker (issue 10 (c), mvtrack.anchors, mvtrack.silterms): the edge-distance
field against the analytic distance, its rows against finite differences of its cost, and the term
alone pulling a displaced start back toward the truth on a rendered textured scene. Off by default."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from conftest import fd_jacobian as _fd_jacobian
from conftest import ring_cameras
from tracking_scenes import textured_views

from mvtrack import anchors as A
from mvtrack import equations as eq
from mvtrack import silterms as ST
from mvtrack.imageops import bilinear
from mvtrack.kinematics import apply_increment, forward_kinematics, rest_pose


def _step_image(u_edge=100, h=240, w=320):
    """A vertical step at column ``u_edge`` (that column mid-grey): the edge lies on its centres."""
    img = np.zeros((h, w), np.uint8)
    img[:, u_edge + 1:] = 220
    img[:, u_edge] = 110
    return img


def test_edge_distance_field_is_the_analytic_distance_up_to_the_cut():
    img = _step_image(100)
    stacks = ST.edge_stacks(img, 2)
    E = stacks[0][:, :, 0]
    uu = np.arange(320.0)[None, :].repeat(240, 0)
    ref = np.minimum(np.abs(uu - 100.0), ST.EDGE_CUT_PX)
    err = np.abs(E - ref)[2:-2]              # rows off the image border
    assert err.max() < 0.5, err.max()
    assert np.all(E[:, 100] == 0.0)          # zero on the edge
    assert E.min() >= 0.0 and E.max() <= ST.EDGE_CUT_PX + 1e-4
    # level 1: half-size, level pixels (the edge at level-1 x = (100 + 0.5) / 2 - 0.5)
    E1 = stacks[1][:, :, 0]
    assert E1.shape == (120, 160)
    u1 = np.arange(160.0)
    ref1 = np.minimum(np.abs(u1 - 49.75), ST.EDGE_CUT_PX / 2)
    assert np.abs(E1[60] - ref1).max() < 1.0
    # the gradient stack: d/du of the distance, +-1 on both sides of the edge
    assert abs(float(stacks[0][120, 104, 1]) - 1.0) < 1e-3 and abs(float(stacks[0][120, 96, 1]) + 1.0) < 1e-3
    # no edge at all: flat at the cut
    flat = ST.edge_stacks(np.full((240, 320), 90, np.uint8), 1)[0]
    assert np.all(flat[:, :, 0] == np.float32(ST.EDGE_CUT_PX)) and not flat[:, :, 1:].any()


def _project(T, pts, cam):
    K = cam.K
    part = pts.part
    p_w = np.einsum("nij,nj->ni", T[part, :3, :3], pts.p_part) + T[part, :3, 3]
    p_c = cam.world_to_cam(p_w)
    return np.stack([K[0, 0] * p_c[:, 0] / p_c[:, 2] + K[0, 2], K[1, 1] * p_c[:, 1] / p_c[:, 2] + K[1, 2]], 1)


def test_edge_rows_match_finite_differences_of_the_cost(body, rng, monkeypatch):
    """Gradient and Gauss-Newton matrix of the edge term over all 39 parameters against numeric
    derivatives of its cost ``w sum E(proj(p))^2`` (E the field's bilinear interpolant; a disc's edge
    off to the left, no cut, Huber off: a smooth field over the body)."""
    monkeypatch.setattr(ST, "EDGE_CUT_PX", 1e4)
    monkeypatch.setattr(A, "EDGE_HUBER_PX", 1e6)
    cam = ring_cameras(1)[0]
    cols = eq.Columns(body)
    d = rng.normal(0, 0.2, body.layout.n)
    d[:3] = [0.05, -0.03, 0.0]
    pose = apply_increment(body, rest_pose(body), d)
    T = forward_kinematics(body, pose)
    uu, vv = np.meshgrid(np.arange(320), np.arange(240))
    img = np.where((uu + 100.0) ** 2 + (vv - 120.0) ** 2 < 130.0**2, 200, 40).astype(np.uint8)
    frame = ST.SilhouetteFrame(None, [], edges=ST.edge_stacks(img, 1))
    ps, starts = [], [0]
    for part in body.parts:
        idx = rng.integers(0, len(part.vertices), 8)
        ps.append(part.vertices[idx] * rng.uniform(0.6, 1.0, (8, 1)))
        starts.append(starts[-1] + 8)
    p = np.concatenate(ps)
    pts = eq.PointSet(p, np.full(len(p), -ST.OUTLINE_INSET_PX), np.ones(len(p)), np.array(starts, np.int64),
                      np.zeros((len(p), 2)))
    anc = A.Anchors([cam], 1, len(body.parts), cols.active, edge_weight=0.7)
    assert anc.edges_on and not anc.silhouette_on and anc.needs_colour
    anc.load([frame])
    anc.sil_pts = [[pts]]
    ne = eq.NormalEquations(len(body.parts), cols.n)
    anc._add_edges(ne, 0, T, True)
    H, g = ne.finish(T, cols)
    E = frame.edges[0][:, :, 0]

    def resid(Td):
        uv = _project(Td, pts, cam)
        return bilinear(E, uv[:, 0], uv[:, 1])

    r = resid(T)
    assert np.all(r > 20) and np.ptp(r) > 10      # the field's smooth part, no kink or cut in between
    w = 0.7 * A.FALLBACK_INFO_RATIO               # no flow points: the fallback information ratio
    assert abs(ne.cost_extra - w * np.sum(r**2)) < 1e-3 * w * np.sum(r**2)
    J = _fd_jacobian(body, pose, resid, cols.n)

    def cost(pose_d):
        return w * np.sum(resid(forward_kinematics(body, pose_d)) ** 2)

    # the gradient of the cost itself, numerically: g = -d cost / 2
    eps = 1e-6
    g_num = np.array([-(cost(apply_increment(body, pose, eps * e)) - cost(apply_increment(body, pose, -eps * e)))
                      / (4 * eps) for e in np.eye(cols.n)])
    H_ref = w * J.T @ J
    assert np.abs(H - H_ref).max() < 0.03 * np.abs(H_ref).max()
    assert np.abs(g - g_num).max() < 0.03 * np.abs(g_num).max()
    # the stats at the final pose (the line's terms)
    anc._add_edges(eq.NormalEquations(len(body.parts), 1), 0, T, False)
    assert anc.last["edges"].n == pts.n and abs(anc.last["edges"].rms - np.sqrt(np.mean(r**2))) < 1e-6


def test_edge_term_alone_pulls_a_displaced_start_toward_the_truth(body):
    """A still subject (textured, over a textured room; 4 views with sensor noise) tracked from a start
    some 4 cm and a few degrees off: with all terms off the increments see no motion and keep the
    error; the edge term alone (no background model) pulls the pose toward the truth, a few mm a
    frame. (The frame-to-frame residual at the corrected pose is larger than with no motion, so the
    tracker's divergence check flags those frames: the term stays off by default.)"""
    from mvtrack.evaluate import frame_errors
    from mvtrack.render import Renderer
    from mvtrack.rig import Layout, Rig
    from mvtrack.tracker import PoseMath, TrackOptions
    from mvtrack.trackrun import track

    cams = ring_cameras(4)
    rig = Rig(fps=30.0, layout=Layout("quad", tuple(c.name for c in cams)), cameras=tuple(cams))
    pm = PoseMath(body)
    rng = np.random.default_rng(4)
    d0 = rng.normal(0, 0.15, body.layout.n)
    d0[:3] = [0.05, -0.03, 0.0]
    pose_true = apply_increment(body, rest_pose(body), d0)
    T_true = pm.fk(pose_true)
    clean = textured_views(Renderer(body, cams, backend="numba"), body, T_true, cams)
    video = [[np.clip(v + rng.normal(0, 1.0, v.shape), 0, 255).astype(np.float32) for v in clean]
             for _ in range(10)]
    d = np.zeros(body.layout.n)
    d[:3] = [0.025, -0.02, 0.015]
    for name, ang in (("upper_arm_r", 0.08), ("thigh_l", 0.06), ("chest", 0.03)):
        sl = body.layout.part_slice(body.names.index(name))
        d[sl] = rng.normal(0, ang, sl.stop - sl.start)
    init_T = pm.fk(pm.apply(pose_true, d))
    off = replace(TrackOptions(), silhouette=False, template=False, refit=False)
    assert not TrackOptions().edges                  # off by default

    def final_error(options):
        from mvtrack import harness as H

        sink = H._ListSink()
        track(rig, body, video, init_T, options, sink)
        return frame_errors(body, sink.frames[-1].T_array(body), T_true)[0], sink.frames[-1]

    err0 = frame_errors(body, init_T, T_true)[0]
    e_off, last_off = final_error(off)
    assert last_off.status == "ok" and "edges" not in last_off.extra.get("terms", {})
    e_edges, last = final_error(replace(off, edges=True))
    assert err0 > 25.0, err0
    assert e_off > 0.8 * err0, (err0, e_off)         # the increments keep the error
    assert e_edges < 0.8 * e_off, (err0, e_off, e_edges)
    assert last.extra["terms"]["edges"]["n"] > 100 and "edges" in last.extra["timings"]


def test_edges_off_by_default():
    from mvtrack.errors import InputError
    from mvtrack.harness import configurations
    from mvtrack.tracker import TrackOptions

    assert TrackOptions().edges is False
    c = configurations()
    assert c["+edges"].edges and not c["terms off"].edges and not c["defaults"].edges
    try:
        TrackOptions(edge_weight=-1.0)
    except InputError:
        pass
    else:
        raise AssertionError("a negative edge weight was accepted")
