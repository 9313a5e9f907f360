import numpy as np
import pytest

from mvtrack.kinematics import (apply_increment, forward_kinematics, increment_between,
                                markers_world, point_jacobian, pose_from_world, rest_pose)


def random_pose(body, rng, scale=0.4):
    return apply_increment(body, rest_pose(body), rng.normal(0, scale, body.layout.n))


def test_default_body_has_39_parameters(body):
    assert len(body.parts) == 12
    assert body.layout.n == 39
    assert body.parts[0].name == "abdomen" and body.parts[0].parent is None
    # a forearm pixel touches 15 of the 39 parameters
    assert len(body.layout.chain_columns(body.index["forearm_r"])) == 15


def test_fk_at_rest_matches_yaml_offsets(body):
    T = forward_kinematics(body, rest_pose(body))
    for j, part in enumerate(body.parts):
        np.testing.assert_allclose(T[j, :3, :3], np.eye(3))
        expect = np.array(part.joint, float)
        k = j
        while body.parent_index[k] >= 0:
            k = body.parent_index[k]
            expect = expect + body.parts[k].joint
        np.testing.assert_allclose(T[j, :3, 3], expect, atol=1e-12)


def test_default_body_proportions(body):
    T = forward_kinematics(body, rest_pose(body))
    names, pts = markers_world(body, T)
    m = dict(zip(names, pts))
    assert m["head_top"][2] == pytest.approx(1.75, abs=0.01)       # ~1.75 m adult
    assert m["foot_r"][2] >= 0.0 and m["foot_r"][2] < 0.03           # standing on the floor
    assert m["shoulder_l"][1] > 0 > m["shoulder_r"][1]               # left towards +y
    assert m["foot_l"][0] > m["ankle_l"][0]                          # facing +x
    lowest = min((T[j, :3, :3] @ p.vertices.T).T[:, 2].min() + T[j, 2, 3] for j, p in enumerate(body.parts))
    assert lowest == pytest.approx(0.0, abs=1e-6)


def test_pose_world_roundtrip(body, rng):
    pose = random_pose(body, rng)
    T = forward_kinematics(body, pose)
    back = pose_from_world(body, T)
    np.testing.assert_allclose(forward_kinematics(body, back), T, atol=1e-12)


def test_increment_rotates_about_own_axes(body):
    """A rotation dof of the forearm moves only the forearm, about the elbow."""
    j = body.index["forearm_r"]
    lay = body.layout
    d = np.zeros(lay.n)
    d[lay.part_slice(j).start + 1] = 0.5  # ry
    T0 = forward_kinematics(body, rest_pose(body))
    T1 = forward_kinematics(body, apply_increment(body, rest_pose(body), d))
    for k in range(len(body.parts)):
        if k != j:
            np.testing.assert_allclose(T1[k], T0[k], atol=1e-12)
    np.testing.assert_allclose(T1[j, :3, 3], T0[j, :3, 3])
    c, s = np.cos(0.5), np.sin(0.5)
    np.testing.assert_allclose(T1[j, :3, :3], [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-12)


def test_root_translation_in_root_frame(body):
    lay = body.layout
    d = np.zeros(lay.n)
    r = lay.part_slice(0)
    d[r.start + 5] = np.pi / 2  # rz: turn left
    pose = apply_increment(body, rest_pose(body), d)
    d2 = np.zeros(lay.n)
    d2[r.start] = 1.0  # tx in the root frame, which now points along world +y
    pose2 = apply_increment(body, pose, d2)
    np.testing.assert_allclose(pose2.t_root - pose.t_root, [0, 1, 0], atol=1e-12)


def test_increment_between_inverts_apply(body, rng):
    pose = random_pose(body, rng)
    d = rng.normal(0, 0.2, body.layout.n)
    np.testing.assert_allclose(increment_between(body, pose, apply_increment(body, pose, d)), d, atol=1e-9)


def _fd_point_jacobian(body, pose, j, p_part, eps=1e-6):
    n = body.layout.n
    J = np.zeros((3, n))
    for k in range(n):
        e = np.zeros(n)
        e[k] = eps
        Ta = forward_kinematics(body, apply_increment(body, pose, e))
        Tb = forward_kinematics(body, apply_increment(body, pose, -e))
        J[:, k] = ((Ta[j, :3, :3] @ p_part + Ta[j, :3, 3]) - (Tb[j, :3, :3] @ p_part + Tb[j, :3, 3])) / (2 * eps)
    return J


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_point_jacobian_finite_differences_every_part(body, seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(body, rng)
    T = forward_kinematics(body, pose)
    for j, part in enumerate(body.parts):
        p_part = part.vertices[rng.integers(len(part.vertices))]
        p_world = T[j, :3, :3] @ p_part + T[j, :3, 3]
        J = point_jacobian(body, T, j, p_world[None])[0]
        np.testing.assert_allclose(J, _fd_point_jacobian(body, pose, j, p_part), atol=1e-8)
        # zero outside the chain
        outside = np.setdiff1d(np.arange(body.layout.n), body.layout.chain_columns(j))
        assert np.all(J[:, outside] == 0)


def test_dof_subset_layout(body):
    arm = body.with_dofs({p.name: () for p in body.parts if p.name not in ("upper_arm_r", "forearm_r")})
    arm = arm.with_dofs({"upper_arm_r": ("ry",), "forearm_r": ("ry",)})
    assert arm.layout.n == 2
    assert arm.layout.labels == ["upper_arm_r.ry", "forearm_r.ry"]
    pose = apply_increment(arm, rest_pose(arm), np.array([-0.3, -0.4]))
    T = forward_kinematics(arm, pose)
    j = arm.index["forearm_r"]
    p = np.array([0.0, 0.0, -0.2])
    J = point_jacobian(arm, T, j, (T[j, :3, :3] @ p + T[j, :3, 3])[None])[0]
    np.testing.assert_allclose(J, _fd_point_jacobian(arm, pose, j, p), atol=1e-8)


def test_apply_increment_equals_part_by_part_integration(body, rng):
    """The vectorised integration equals the definition, one part at a time: the root's translation
    dofs along its axes, every rotation R_local <- R_local exp(w); parts whose dofs are all zero keep
    their rotation bit for bit."""
    from mvtrack.body import DOF_NAMES
    from mvtrack.rotations import exp_so3

    lay = body.layout
    for _ in range(20):
        pose = random_pose(body, rng)
        d = rng.normal(0, 0.3, lay.n)
        d[rng.random(lay.n) < 0.4] = 0.0
        R, t = pose.R_local.copy(), pose.t_root.copy()
        for j, part in enumerate(body.parts):
            v = np.zeros(6)
            for k, name in zip(range(lay.part_slice(j).start, lay.part_slice(j).stop), part.dof):
                v[DOF_NAMES.index(name)] = d[k]
            t = t + R[j] @ v[:3]
            if np.any(v[3:]):
                R[j] = R[j] @ exp_so3(v[3:])
            else:
                np.testing.assert_array_equal(apply_increment(body, pose, d).R_local[j], pose.R_local[j])
        out = apply_increment(body, pose, d)
        np.testing.assert_allclose(out.R_local, R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.t_root, t, rtol=0, atol=1e-12)
