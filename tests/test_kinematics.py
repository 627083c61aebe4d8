"""Forward kinematics of the 26-DOF hand and the curvature measures of eq 11.

The exactness tests compare against an independent reference written here as an explicit
product of 4x4 homogeneous matrices, built from the raw TOML values (not from HandModel).
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from common.hand_model import FINGERS, HandModel, load_default_hand, load_hand_model, open_hand_pose
from common.kinematics import (
    N_POINTS,
    POINT_BASE,
    POINT_J2,
    POINT_RING,
    POINT_TIP,
    chain_points,
    curvatures_rad,
    finger_points_root,
    forward_kinematics,
    inverse_sinc,
)

DEFAULT_TOML = Path(str(resources.files("common") / "data" / "default_hand.toml"))


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def raw() -> dict:
    return tomllib.loads(DEFAULT_TOML.read_text())


# --- the independent reference -------------------------------------------------------------


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def Tx(d):
    T = np.eye(4)
    T[0, 3] = d
    return T


def Trans(p):
    T = np.eye(4)
    T[:3, 3] = p
    return T


def reference_points(pose: np.ndarray, raw: dict) -> np.ndarray:
    """(26,) -> (5, 5, 3): base, joint 2, joint 3, tip, ring per finger, in the parent frame."""
    root2parent = Trans(pose[0:3])
    root2parent[:3, :3] = Rotation.from_rotvec(pose[3:6]).as_matrix()
    frac = raw["ring_marker"]["fraction_of_distal"]
    out = np.zeros((5, 5, 3))
    for i, name in enumerate(FINGERS):
        f = raw["finger"][name]
        roll, pitch, yaw = f["base_rpy_rad"]
        base2root = Trans(f["base_position_m"]) @ Rz(yaw) @ Ry(pitch) @ Rx(roll)
        L1, L2, L3 = f["link_lengths_m"]
        abd, f1, f2, f3 = pose[6 + 4 * i: 10 + 4 * i]
        T_base = root2parent @ base2root @ Rz(abd) @ Ry(f1)
        T_j1 = T_base @ Tx(L1) @ Ry(f2)
        T_j2 = T_j1 @ Tx(L2) @ Ry(f3)
        T_tip = T_j2 @ Tx(L3)
        T_ring = T_j2 @ Tx(frac * L3)
        for k, T in enumerate((T_base, T_j1, T_j2, T_tip, T_ring)):
            out[i, k] = (T @ np.array([0, 0, 0, 1.0]))[:3]
    return out


def random_poses(rng, hand, n, spread=0.5):
    """Poses with random root (any rotation) and finger angles up to `spread` past the limits."""
    pose = np.zeros((n, 26))
    pose[:, 0:3] = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    pose[:, 3:6] = axis * rng.uniform(0, np.pi, (n, 1))
    lo, hi = hand.limits_rad[..., 0], hand.limits_rad[..., 1]
    pose[:, 6:] = rng.uniform(lo - spread, hi + spread, (n, 5, 4)).reshape(n, 20)
    return pose


# --- smoke ---------------------------------------------------------------------------------


def test_smoke_open_hand(hand):
    fk = forward_kinematics(open_hand_pose(), hand)
    assert fk.points_m.shape == (5, N_POINTS, 3)
    assert np.all(np.isfinite(fk.points_m))
    np.testing.assert_allclose(fk.root2parent, np.eye(4), atol=1e-15)
    np.testing.assert_allclose(fk.points_m[:, POINT_BASE], hand.base2root[:, :3, 3], atol=1e-15)
    np.testing.assert_array_equal(fk.tips_m, fk.points_m[:, POINT_TIP])
    np.testing.assert_array_equal(fk.ring_m, fk.points_m[:, POINT_RING])
    np.testing.assert_array_equal(fk.root_m, [0, 0, 0])
    # Fingertips of the open hand lie ahead of the wrist (+x) and the MCPs.
    assert np.all(fk.tips_m[:, 0] > fk.points_m[:, POINT_BASE, 0])


# --- shapes --------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (7,), (2, 3, 4)])
def test_forward_kinematics_batch_shapes(hand, batch):
    rng = np.random.default_rng(len(batch))
    n = int(np.prod(batch, dtype=int))
    flat = random_poses(rng, hand, n)
    poses = flat.reshape(batch + (26,))
    fk = forward_kinematics(poses, hand)
    assert fk.points_m.shape == batch + (5, 5, 3)
    assert fk.root2parent.shape == batch + (4, 4)
    assert fk.tips_m.shape == batch + (5, 3)
    assert fk.root_m.shape == batch + (3,)
    # Batched evaluation equals one-at-a-time evaluation.
    one = np.stack([forward_kinematics(p, hand).points_m for p in flat])
    np.testing.assert_allclose(fk.points_m.reshape((n, 5, 5, 3)), one, atol=1e-15)


@pytest.mark.parametrize("batch", [(), (7,), (2, 3, 4)])
def test_finger_points_root_batch_shapes(hand, batch):
    rng = np.random.default_rng(10 + len(batch))
    angles = rng.uniform(-1, 1, batch + (5, 4))
    pts = finger_points_root(angles, hand)
    assert pts.shape == batch + (5, 5, 3)
    flat = angles.reshape((-1, 5, 4))
    one = np.stack([finger_points_root(a, hand) for a in flat])
    np.testing.assert_allclose(pts.reshape(one.shape), one, atol=1e-15)
    # finger_points_root is forward_kinematics with an identity root.
    pose = np.concatenate([np.zeros(batch + (6,)), angles.reshape(batch + (20,))], axis=-1)
    np.testing.assert_allclose(forward_kinematics(pose, hand).points_m, pts, atol=1e-15)


def test_chain_points_broadcasts_one_finger(hand):
    rng = np.random.default_rng(5)
    angles = rng.uniform(-1, 1, (9, 4))
    pts = chain_points(angles, hand.base2root[2], hand.link_lengths_m[2], hand.ring_offsets_m[2])
    assert pts.shape == (9, 5, 3)
    full = np.zeros((9, 5, 4))
    full[:, 2] = angles
    np.testing.assert_allclose(pts, finger_points_root(full, hand)[:, 2], atol=1e-15)


def test_compiled_finger_points_match_chain_points(hand):
    """ObservationModel.finger_points by the compiled loop (common/kinematics_kernel.py) equals
    chain_points (the numpy reference, kernel="numpy") to 1e-12, joint limits and beyond."""
    from common import kinematics_kernel
    from common.obs_model import ObservationModel

    if not kinematics_kernel.available():
        pytest.skip("numba kernel unavailable")
    rng = np.random.default_rng(6)
    finger = rng.integers(0, 5, 2000)
    angles = rng.uniform(-2.0, 2.5, (2000, 4))
    compiled = ObservationModel(hand).finger_points(finger, angles)
    reference = ObservationModel(hand, kernel="numpy").finger_points(finger, angles)
    assert compiled.shape == (2000, 5, 3)
    np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-12)


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(25,), (27,), (3, 25), (26, 1), ()])
def test_forward_kinematics_rejects_wrong_trailing_shape(hand, shape):
    with pytest.raises(ValueError, match="pose"):
        forward_kinematics(np.zeros(shape), hand)


@pytest.mark.parametrize("shape", [(20,), (5, 3), (4, 4), (3, 5, 5), (4,)])
def test_finger_points_root_rejects_wrong_trailing_shape(hand, shape):
    with pytest.raises(ValueError, match="finger_angles_rad"):
        finger_points_root(np.zeros(shape), hand)


@pytest.mark.parametrize("shape", [(3,), (5,), (2, 3)])
def test_chain_points_rejects_wrong_trailing_shape(hand, shape):
    with pytest.raises(ValueError, match="angles_rad"):
        chain_points(np.zeros(shape), hand.base2root[1], hand.link_lengths_m[1], 0.01)


def test_curvatures_reject_wrong_shape(hand):
    with pytest.raises(ValueError):
        curvatures_rad(np.zeros((4, 4)), hand)


# --- exactness -----------------------------------------------------------------------------


def test_forward_kinematics_matches_homogeneous_matrix_reference(hand, raw):
    rng = np.random.default_rng(20)
    poses = random_poses(rng, hand, 300)
    got = forward_kinematics(poses, hand).points_m
    ref = np.stack([reference_points(p, raw) for p in poses])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_reference_agrees_on_the_root_transform(hand):
    rng = np.random.default_rng(21)
    poses = random_poses(rng, hand, 50)
    fk = forward_kinematics(poses, hand)
    np.testing.assert_allclose(fk.root2parent[:, :3, :3], Rotation.from_rotvec(poses[:, 3:6]).as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(fk.root_m, poses[:, 0:3], atol=0)


def test_link_lengths_preserved(hand):
    rng = np.random.default_rng(22)
    pts = forward_kinematics(random_poses(rng, hand, 500, spread=2.0), hand).points_m
    seg = np.linalg.norm(np.diff(pts[..., :4, :], axis=-2), axis=-1)  # base-j1, j1-j2, j2-tip
    np.testing.assert_allclose(seg, np.broadcast_to(hand.link_lengths_m, seg.shape), rtol=0, atol=1e-14)
    ring = np.linalg.norm(pts[..., POINT_RING, :] - pts[..., POINT_J2, :], axis=-1)
    np.testing.assert_allclose(ring, np.broadcast_to(hand.ring_offsets_m, ring.shape), atol=1e-14)
    # The ring marker lies on the distal link, between the DIP (IP) joint and the tip.
    to_tip = np.linalg.norm(pts[..., POINT_TIP, :] - pts[..., POINT_RING, :], axis=-1)
    np.testing.assert_allclose(ring + to_tip, np.broadcast_to(hand.link_lengths_m[:, 2], ring.shape),
                               atol=1e-14)


def test_open_hand_fingers_are_straight_along_their_rest_direction(hand):
    pts = finger_points_root(np.zeros((5, 4)), hand)
    x_rest = hand.base2root[:, :3, 0]  # the rest frame's +x runs along the straight finger
    cum = np.concatenate([np.zeros((5, 1)), np.cumsum(hand.link_lengths_m, axis=1)], axis=1)
    expected = hand.base2root[:, None, :3, 3] + cum[:, :, None] * x_rest[:, None, :]
    np.testing.assert_allclose(pts[:, :4], expected, atol=1e-15)
    # Index..little point forwards (+x) in the root frame when open.
    assert np.all(x_rest[1:, 0] > 0.98)


def test_abduction_keeps_the_finger_straight(hand):
    ang = np.zeros((5, 4))
    ang[:, 0] = 0.3
    pts = finger_points_root(ang, hand)
    length = np.linalg.norm(pts[:, POINT_TIP] - pts[:, POINT_BASE], axis=-1)
    np.testing.assert_allclose(length, hand.finger_lengths_m, atol=1e-15)


# --- conventions ---------------------------------------------------------------------------


@pytest.mark.parametrize("joint", [1, 2, 3])
def test_positive_flexion_moves_the_fingertip_towards_the_palm(hand, joint):
    """Index..little: positive MCP / PIP / DIP flexion moves the tip towards -z (palmar)."""
    open_tip = finger_points_root(np.zeros((5, 4)), hand)[:, POINT_TIP]
    for sign in (+1, -1):
        ang = np.zeros((5, 4))
        ang[:, joint] = sign * 0.3
        tip = finger_points_root(ang, hand)[:, POINT_TIP]
        dz = tip[1:, 2] - open_tip[1:, 2]
        assert np.all(sign * dz < -1e-3), (joint, sign, dz)
        # Flexion stays in the finger's plane: no sideways (y) motion for the middle finger,
        # whose rest frame is aligned with the root.
        assert abs(tip[2, 1] - open_tip[2, 1]) < 1e-15


def test_positive_thumb_flexion_moves_towards_its_base_minus_z(hand):
    base2root = hand.base2root[0]
    root2base = np.linalg.inv(base2root)
    open_tip = finger_points_root(np.zeros((5, 4)), hand)[0, POINT_TIP]
    for joint in (1, 2, 3):
        ang = np.zeros((5, 4))
        ang[0, joint] = 0.3
        tip = finger_points_root(ang, hand)[0, POINT_TIP]
        d_local = root2base[:3, :3] @ (tip - open_tip)
        assert d_local[2] < -1e-3 and abs(d_local[1]) < 1e-15


def test_positive_abduction_moves_the_index_towards_the_thumb(hand):
    open_pts = finger_points_root(np.zeros((5, 4)), hand)
    ang = np.zeros((5, 4))
    ang[:, 0] = 0.2
    pts = finger_points_root(ang, hand)
    assert pts[1, POINT_TIP, 1] - open_pts[1, POINT_TIP, 1] > 0.01  # index tip towards +y
    # Abduction turns index..little about the root z axis here: z is unchanged.
    np.testing.assert_allclose(pts[1:, POINT_TIP, 2], open_pts[1:, POINT_TIP, 2], atol=1e-15)
    assert np.all(pts[1:, POINT_TIP, 1] > open_pts[1:, POINT_TIP, 1])
    ang[:, 0] = -0.2
    assert finger_points_root(ang, hand)[1, POINT_TIP, 1] < open_pts[1, POINT_TIP, 1]


def test_thumb_is_on_the_plus_y_side(hand):
    base = hand.base2root[:, :3, 3]
    assert base[1, 1] > base[2, 1] > base[3, 1] > base[4, 1]  # index..little MCPs, radial to ulnar
    tips = finger_points_root(np.zeros((5, 4)), hand)[:, POINT_TIP]
    assert tips[0, 1] > tips[1, 1] + 0.03  # the open thumb reaches out radially (+y)


# --- the root pose -------------------------------------------------------------------------


def test_root_pose_is_applied_as_a_rigid_transform(hand):
    rng = np.random.default_rng(30)
    poses = random_poses(rng, hand, 200)
    local = poses.copy()
    local[:, :6] = 0.0
    p_root = forward_kinematics(local, hand).points_m
    p_parent = forward_kinematics(poses, hand).points_m
    R = Rotation.from_rotvec(poses[:, 3:6]).as_matrix()
    expected = np.einsum("nij,nfpj->nfpi", R, p_root) + poses[:, None, None, 0:3]
    np.testing.assert_allclose(p_parent, expected, atol=1e-14)
    # Rigid invariance: every pairwise distance between the 25 points is unchanged.
    a, b = p_root.reshape(-1, 25, 3), p_parent.reshape(-1, 25, 3)
    da = np.linalg.norm(a[:, :, None] - a[:, None], axis=-1)
    db = np.linalg.norm(b[:, :, None] - b[:, None], axis=-1)
    np.testing.assert_allclose(db, da, atol=1e-14)
    assert np.abs(p_parent - p_root).max() > 0.1  # the root pose did move the points


def test_root_translation_alone_shifts_every_point(hand):
    pose = open_hand_pose(root_t_m=(0.1, -0.2, 0.3))
    np.testing.assert_allclose(forward_kinematics(pose, hand).points_m,
                               finger_points_root(np.zeros((5, 4)), hand) + [0.1, -0.2, 0.3], atol=1e-15)


def test_root_rotation_quarter_turn_about_z(hand):
    pose = open_hand_pose(root2parent_rotvec_rad=(0, 0, np.pi / 2))
    p = forward_kinematics(pose, hand).points_m
    q = finger_points_root(np.zeros((5, 4)), hand)
    np.testing.assert_allclose(p[..., 0], -q[..., 1], atol=1e-15)  # x' = -y
    np.testing.assert_allclose(p[..., 1], q[..., 0], atol=1e-15)  # y' = x
    np.testing.assert_allclose(p[..., 2], q[..., 2], atol=1e-15)


# --- inverse sinc and curvature (eq 11) ----------------------------------------------------


def test_inverse_sinc_inverts_sinc():
    x = np.linspace(1e-4, np.pi - 1e-4, 20001)
    np.testing.assert_allclose(inverse_sinc(np.sin(x) / x), x, rtol=0, atol=1e-9)


def test_inverse_sinc_ends_and_clipping():
    np.testing.assert_array_equal(inverse_sinc(np.array([1.0, 1.5])), [0.0, 0.0])
    np.testing.assert_allclose(inverse_sinc(np.array([0.0, -0.3])), [np.pi, np.pi], atol=1e-12)
    assert inverse_sinc(np.array(2 / np.pi)) == pytest.approx(np.pi / 2, abs=1e-12)
    y = np.linspace(0, 1, 1001)
    x = inverse_sinc(y)
    assert x.shape == y.shape and np.all(np.diff(x) < 0)  # strictly decreasing


def _ref_inverse_sinc(y):
    if y >= 1.0:
        return 0.0
    return brentq(lambda x: np.sinc(x / np.pi) - y, 0.0, np.pi, xtol=1e-15)


def test_curvature_matches_eq_11_reference(hand, raw):
    """C = 2 InvSinc(d / L): minor from the base joint (L = finger), major from the root origin
    (L = palm segment |base| + finger), checked with an independent root finder and FK."""
    rng = np.random.default_rng(40)
    lo, hi = hand.limits_rad[..., 0], hand.limits_rad[..., 1]
    angles = rng.uniform(lo, hi, (40, 5, 4))
    major, minor = curvatures_rad(angles, hand)
    assert major.shape == minor.shape == (40, 5)
    for n in range(40):
        pose = np.concatenate([np.zeros(6), angles[n].reshape(20)])
        pts = reference_points(pose, raw)
        for i, name in enumerate(FINGERS):
            f = raw["finger"][name]
            L = sum(f["link_lengths_m"])
            palm = np.linalg.norm(f["base_position_m"])
            d_minor = np.linalg.norm(pts[i, 3] - pts[i, 0])
            d_major = np.linalg.norm(pts[i, 3])
            assert minor[n, i] == pytest.approx(2 * _ref_inverse_sinc(d_minor / L), abs=1e-7)
            assert major[n, i] == pytest.approx(2 * _ref_inverse_sinc(d_major / (L + palm)), abs=1e-7)


def test_minor_curvature_zero_for_a_straight_finger(hand):
    # Any abduction and MCP flexion: the finger itself is still straight.
    ang = np.zeros((3, 5, 4))
    ang[1, :, 0] = 0.25
    ang[2, :, 1] = 0.8
    major, minor = curvatures_rad(ang, hand)
    np.testing.assert_allclose(minor, 0.0, atol=1e-6)  # sqrt-conditioned near d = L
    assert np.all(major[2] > major[0] + 0.3)  # MCP flexion does bend the palm-finger chain


def test_pip_only_curvature_closed_form(hand):
    """Bending only PIP by theta: d^2 = a^2 + b^2 + 2ab cos(theta), a = L1, b = L2 + L3."""
    theta = np.linspace(0.05, 1.7, 12)
    ang = np.zeros((len(theta), 5, 4))
    ang[:, :, 2] = theta[:, None]
    _, minor = curvatures_rad(ang, hand)
    for i in range(5):
        a, b = hand.link_lengths_m[i, 0], hand.link_lengths_m[i, 1:].sum()
        d = np.sqrt(a * a + b * b + 2 * a * b * np.cos(theta))
        ref = [2 * _ref_inverse_sinc(v) for v in d / (a + b)]
        np.testing.assert_allclose(minor[:, i], ref, atol=1e-9)


def test_curvature_grows_with_uniform_flexion(hand):
    theta = np.linspace(0.0, 1.4, 141)
    ang = np.zeros((len(theta), 5, 4))
    ang[:, :, 1:] = theta[:, None, None]
    major, minor = curvatures_rad(ang, hand)
    assert np.all(np.diff(minor, axis=0) > 0)
    # The major measure starts from the palm-finger kink of the open hand; the ring and little
    # MCPs sit slightly palmar (z < 0) so the first few hundredths of a radian of flexion
    # straighten the root-to-tip chain a little. From 0.1 rad on it grows for every finger.
    start = np.searchsorted(theta, 0.1)
    assert np.all(np.diff(major[start:], axis=0) > 0)
    assert np.all(minor[-1] > 3.0)  # a fist-like curl: several radians


def test_curvature_range(hand):
    rng = np.random.default_rng(41)
    ang = rng.uniform(-np.pi, np.pi, (5000, 5, 4))
    major, minor = curvatures_rad(ang, hand)
    for c in (major, minor):
        assert np.all(np.isfinite(c))
        assert np.all((c >= 0) & (c <= 2 * np.pi))
    assert minor.max() > 5.0  # the range is used, not stuck near 0


# --- the left hand: the same angles give the mirrored posture ------------------------------

M3 = np.diag([1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def left() -> HandModel:
    return load_default_hand("left")


def _random_fingers(hand, n, seed):
    lo, hi = hand.limits_rad[..., 0], hand.limits_rad[..., 1]
    return np.random.default_rng(seed).uniform(lo, hi, (n, 5, 4))


def test_left_fk_is_the_mirror_of_the_right_for_random_postures(hand, left):
    angles = _random_fingers(hand, 500, 1)
    np.testing.assert_allclose(finger_points_root(angles, left), finger_points_root(angles, hand) @ M3,
                               atol=1e-12, rtol=0)
    # full poses: a mirrored root pose (M R M, M t) keeps the identity in the parent frame
    pose_r = np.zeros((500, 26))
    pose_r[:, 6:] = angles.reshape(500, 20)
    rng = np.random.default_rng(2)
    pose_r[:, :3] = rng.uniform(-0.3, 0.3, (500, 3))
    pose_r[:, 3:6] = rng.uniform(-2, 2, (500, 3))
    Rr = Rotation.from_rotvec(pose_r[:, 3:6]).as_matrix()
    pose_l = pose_r.copy()
    pose_l[:, :3] = pose_r[:, :3] @ M3
    pose_l[:, 3:6] = Rotation.from_matrix(M3 @ Rr @ M3).as_rotvec()
    pts_r = forward_kinematics(pose_r, hand).points_m
    pts_l = forward_kinematics(pose_l, left).points_m
    np.testing.assert_allclose(pts_l, pts_r @ M3, atol=1e-12, rtol=0)


def test_left_fk_matches_the_explicit_matrix_product(left):
    angles = _random_fingers(left, 20, 3)
    for a in angles:
        pts = finger_points_root(a, left)
        for f in range(5):
            T = left.base2root[f] @ Rz(a[f, 0]) @ Ry(a[f, 1])
            ref = [T[:3, 3]]
            for k in range(3):
                T = T @ Tx(left.link_lengths_m[f, k])
                ref.append(T[:3, 3])
                if k < 2:
                    T = T @ Ry(a[f, k + 2])
            np.testing.assert_allclose(pts[f, :4], ref, atol=1e-12)


def test_left_curvatures_equal_the_right(hand, left):
    angles = _random_fingers(hand, 200, 4)
    for a, b in zip(curvatures_rad(angles, hand), curvatures_rad(angles, left), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_left_finger_ik_round_trip(hand, left):
    from common.ik import FingerIK

    ik_l, ik_r = FingerIK(left), FingerIK(hand)
    angles = _random_fingers(left, 300, 5)
    angles[..., 3] = left.dip_over_pip * angles[..., 2]  # the coupled postures FingerIK solves
    angles = left.clip_fingers(angles)
    ok = np.isclose(angles[..., 3], left.dip_over_pip * angles[..., 2], rtol=0, atol=1e-15)
    rings = finger_points_root(angles, left)[..., POINT_RING, :]
    for f in range(1, 5):
        res = ik_l.solve(f, rings[ok[:, f], f])
        assert res.feasible.all()
        np.testing.assert_allclose(res.angles_rad, angles[ok[:, f], f], atol=1e-8)
        # and the same solution the right hand finds for the mirrored target
        res_r = ik_r.solve(f, rings[ok[:, f], f] @ M3)
        np.testing.assert_allclose(res.angles_rad, res_r.angles_rad, atol=1e-12)
        assert ik_l.reach_m(f) == ik_r.reach_m(f)


def test_left_thumb_table_and_solver(hand, left):
    from common.ik import HandIK, ThumbIK, build_thumb_table

    tab_l, tab_r = build_thumb_table(left), build_thumb_table(hand)
    np.testing.assert_array_equal(tab_l.angles_rad, tab_r.angles_rad)
    np.testing.assert_allclose(tab_l.ring_root_m, tab_r.ring_root_m @ M3, atol=1e-15)
    np.testing.assert_allclose(tab_l.distance_m, tab_r.distance_m, atol=1e-15)
    thumb = ThumbIK(left)
    angles = _random_fingers(left, 200, 6)[:, 0]
    rings = finger_points_root(np.broadcast_to(angles[:, None], (200, 5, 4)), left)[:, 0, POINT_RING]
    res = thumb.solve(rings)
    assert res.feasible.mean() > 0.97
    got = finger_points_root(np.broadcast_to(res.angles_rad[:, None], (200, 5, 4)), left)[:, 0, POINT_RING]
    assert np.median(np.linalg.norm(got - rings, axis=-1)[res.feasible]) < 1e-5
    assert HandIK(left, thumb).solve(0, rings[:5]).feasible.all() == res.feasible[:5].all()


def test_left_ring_fit_jacobian_and_recovery(hand, left):
    from common.ring_fit import RingFit, RingFitConfig, RingRays

    fit = RingFit(left, RingFitConfig(sigma_px=0.001, iterations=6, gate_px=60.0))
    truth = _random_fingers(left, 1, 7)[0]
    truth[1:, 3] = left.dip_over_pip * truth[1:, 2]
    truth = left.clip_fingers(truth)
    ring, J = fit.ring_and_jacobian(truth)
    np.testing.assert_allclose(ring, finger_points_root(truth, left)[:, POINT_RING], atol=1e-12)
    eps = 1e-7
    numeric = np.stack([(fit.rings((truth + eps * fit._dirs[:, p])[:, None])[:, 0] - ring) / eps
                        for p in range(4)], axis=-1)
    np.testing.assert_allclose(J, numeric, atol=1e-6)
    origins = [np.array([0.3, -0.2, 0.5]), np.array([-0.3, -0.2, 0.5])]
    dirs = [(ring - o) / np.linalg.norm(ring - o, axis=1, keepdims=True) for o in origins]
    rays = RingRays.build(origins, dirs, [np.eye(5), np.eye(5)], [600.0, 600.0])
    start = left.clip_fingers(truth + np.array([0.0, 0.04, -0.05, 0.0]))
    out, fitted = fit.fit(start, rays)
    assert fitted.all()
    assert np.median(np.linalg.norm(fit.rings(out[:, None])[:, 0] - ring, axis=1)) < 1e-5
    # the right hand's fit on the mirrored rays takes the same steps in joint space
    fit_r = RingFit(hand, RingFitConfig(sigma_px=0.001, iterations=6, gate_px=60.0))
    rays_r = RingRays.build([o @ M3 for o in origins], [d @ M3 for d in dirs], [np.eye(5), np.eye(5)],
                            [600.0, 600.0])
    out_r, fitted_r = fit_r.fit(start, rays_r)
    np.testing.assert_array_equal(fitted_r, fitted)
    np.testing.assert_allclose(out, out_r, atol=1e-9)


def test_left_obs_model_geometry_is_mirrored(hand, left):
    from common.obs_model import ObservationModel, _behind_palm

    om_l, om_r = ObservationModel(left, kernel="numpy"), ObservationModel(hand, kernel="numpy")
    angles = _random_fingers(hand, 50, 8)
    finger = np.tile(np.arange(5), 10)
    flat = angles.reshape(-1, 5, 4)[np.arange(50) // 5, finger]
    np.testing.assert_allclose(om_l.finger_points(finger, flat), om_r.finger_points(finger, flat) @ M3,
                               atol=1e-12)
    cam = np.array([[0.03, 0.2, -0.4], [0.05, -0.1, 0.5]])  # palmar (thumb side), dorsal
    pts = finger_points_root(angles, hand)[..., POINT_RING, :].reshape(-1, 3)
    hidden_r = _behind_palm(cam, pts, hand)
    np.testing.assert_array_equal(_behind_palm(cam @ M3, pts @ M3, left), hidden_r)
    assert 0 < hidden_r.mean() < 1  # the check above compares something
