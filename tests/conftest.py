"""Shared fixtures: the default body, a 4-camera ring rig, seeded generators."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack.body import load_default_body
from mvtrack.camera import Camera, look_at
from mvtrack.rig import Layout, Rig


def fd_jacobian(body, pose, resid, n, eps=1e-6):
    """(R, n) central finite differences of ``resid(T_world_part)`` over the pose increments
    (mvtrack.kinematics.apply_increment) at ``pose``."""
    from mvtrack.kinematics import apply_increment, forward_kinematics

    J = []
    for k in range(n):
        d = np.zeros(n)
        d[k] = eps
        rp = resid(forward_kinematics(body, apply_increment(body, pose, d)))
        rm = resid(forward_kinematics(body, apply_increment(body, pose, -d)))
        J.append((rp - rm) / (2 * eps))
    return np.array(J).T


@pytest.fixture(scope="session")
def body():
    return load_default_body()


def ring_cameras(n=4, radius=4.0, height=1.5, size=(320, 240), f=300.0, target=(0, 0, 1.0),
                 dist=None, offset_deg=0.0):
    cams = []
    w, h = size
    for i in range(n):
        a = np.deg2rad(offset_deg) + 2 * np.pi * i / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        K = np.array([[f, 0, (w - 1) / 2 + 3.0], [0, f * 1.02, (h - 1) / 2 - 2.0], [0, 0, 1]])
        cams.append(Camera(name=f"cam{i + 1}", size=size, K=K,
                           dist=np.zeros(5) if dist is None else dist,
                           R_world_cam=look_at(eye, target), t_world_cam=eye))
    return cams


@pytest.fixture
def ring_rig():
    cams = ring_cameras()
    return Rig(fps=30.0, layout=Layout("quad", tuple(c.name for c in cams)), cameras=tuple(cams))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
