"""Hypothesis generation (paper III-A-3, III-C): root candidates, flip choice, multi-camera root
refinement with a root prior, constant-velocity root prediction, finger hypotheses along the
fingertip rays, triangulation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.geometry import (
    invert_transform,
    make_transform,
    pose_to_transform,
    rot_x,
    rotation_angle_rad,
    rotvec_to_matrix,
    transform_points,
)
from common.hand_model import HandModel, load_hand_model
from common.hypotheses import (
    SOURCE_RAY,
    SOURCE_TRIANGULATED,
    RayBundle,
    RootPrior,
    choose_candidate,
    marker_observations,
    multi_camera_rms_px,
    predict_root,
    ray_bundle,
    ray_hypotheses,
    refine_root_world,
    root_candidates,
    triangulate_midpoint,
    triangulated_targets,
)
from common.ik import HandIK
from common.kinematics import POINT_RING, chain_points, forward_kinematics
from common.observation import ideal_observation, marker_corners_marker_frame
from common.rig import default_sim_rig_path, load_rig
from sim.motion import GloveMotion

T0_NS = 1_800_000_000_000_000_000
FRAME_NS = 33_333_333
DORSAL = 0


@pytest.fixture(scope="module")
def hand() -> HandModel:
    return load_hand_model()


@pytest.fixture(scope="module")
def rig():
    return load_rig(default_sim_rig_path())


@pytest.fixture(scope="module")
def ik(hand) -> HandIK:
    return HandIK.for_hypotheses(hand)


def motion_poses(hand, seed: int, n: int, stride: int = 61) -> tuple[np.ndarray, np.ndarray]:
    t = T0_NS + FRAME_NS * stride * np.arange(n, dtype=np.int64)
    return t, GloveMotion(hand, seed=seed).pose(t)


def root2cam_of(pose, cam) -> np.ndarray:
    return cam.world2cam @ pose_to_transform(pose[3:6], pose[0:3])


def rot_deg(A, B) -> float:
    return float(np.degrees(rotation_angle_rad(A[:3, :3], B[:3, :3])))


def pos_mm(A, B) -> float:
    return float(1000 * np.linalg.norm(A[:3, 3] - B[:3, 3]))


def view_angle_deg(root2cam, hand) -> float:
    """Angle between the dorsal marker's normal and the direction to the camera."""
    m2c = root2cam @ hand.palm_markers[DORSAL].marker2root
    to_cam = -m2c[:3, 3] / np.linalg.norm(m2c[:3, 3])
    return float(np.degrees(np.arccos(np.clip(m2c[:3, 2] @ to_cam, -1, 1))))


def coupled(pose, hand) -> np.ndarray:
    """The pose with the exact natural coupling DIP = k PIP on index..little."""
    p = pose.copy()
    for f in range(1, 5):
        p[6 + 4 * f + 3] = hand.dip_over_pip * p[6 + 4 * f + 2]
    return p


# --- root candidates and the flip -------------------------------------------------------

def test_root_candidates_contain_the_true_root_on_ideal_corners(hand, rig):
    t, poses = motion_poses(hand, seed=11, n=60)
    checked = 0
    for x, p in zip(t, poses, strict=True):
        for cam in rig.cameras.values():
            obs = ideal_observation(p, cam, hand, int(x))
            if DORSAL not in obs.markers:
                continue
            truth = root2cam_of(p, cam)
            cands = root_candidates(obs, cam, hand)
            assert {c.marker_id for c in cands} == {DORSAL} and {c.cam_id for c in cands} == {cam.cam_id}
            assert len(cands) == 2 and {c.rank for c in cands} == {0, 1}
            err = [np.abs(c.root2cam - truth).max() for c in cands]
            true_c, flip = cands[int(np.argmin(err))], cands[int(np.argmax(err))]
            assert min(err) < 1e-6
            assert true_c.err_px < 1e-6
            view = view_angle_deg(truth, hand)
            if view > 10.0:  # the planar flip: the marker tilted the other way, about twice the view angle
                assert rot_deg(flip.root2cam, truth) > 1.5 * view
                assert flip.err_px > true_c.err_px
            checked += 1
    assert checked >= 60


def test_root_candidates_ignore_unknown_markers(hand, rig):
    cam = rig.cameras["cam0"]
    _, poses = motion_poses(hand, seed=11, n=5)
    obs = ideal_observation(poses[0], cam, hand, T0_NS)
    assert DORSAL in obs.markers
    extra = dataclasses.replace(obs, markers={**obs.markers, 42: obs.markers[DORSAL] + 3.0})
    cands = root_candidates(extra, cam, hand)
    assert len(cands) == 2 and all(c.marker_id == DORSAL for c in cands)


def test_choose_candidate_by_continuity(hand, rig):
    """With noisy corners the flip often has the lower corner error; a previous pose near the
    truth settles it whenever the two are within the ambiguity ratio."""
    t, poses = motion_poses(hand, seed=11, n=120, stride=37)
    rng = np.random.default_rng(3)
    decided_by_previous = 0
    checked = 0
    for x, p in zip(t, poses, strict=True):
        for cam in rig.cameras.values():
            obs = ideal_observation(p, cam, hand, int(x), noise_px=0.3, rng=rng)
            if DORSAL not in obs.markers:
                continue
            truth = root2cam_of(p, cam)
            if view_angle_deg(truth, hand) < 25.0:  # both solutions nearly equal: nothing to choose
                continue
            cands = root_candidates(obs, cam, hand)
            best_err = min(c.err_px for c in cands)
            close = [c for c in cands if c.err_px <= 4.0 * max(best_err, 0.05)]
            if len(close) < 2:
                continue
            right = min(cands, key=lambda c: rot_deg(c.root2cam, truth))
            previous = make_transform(truth[:3, :3] @ rot_x(np.radians(3.0)), truth[:3, 3] + 0.002)
            chosen = choose_candidate(cands, previous, ambiguity_ratio=4.0)
            assert chosen is right
            assert rot_deg(chosen.root2cam, truth) < 10.0
            if choose_candidate(cands, None) is not right:
                decided_by_previous += 1
            checked += 1
    assert checked >= 30
    assert decided_by_previous >= 3  # the corner error alone would have taken the flip


def test_choose_candidate_without_candidates_or_previous(hand, rig):
    assert choose_candidate([], None) is None
    assert choose_candidate([], np.eye(4)) is None
    cam = rig.cameras["cam0"]
    _, poses = motion_poses(hand, seed=11, n=1)
    cands = root_candidates(ideal_observation(poses[0], cam, hand, T0_NS), cam, hand)
    assert choose_candidate(cands, None) is min(cands, key=lambda c: c.err_px)


# --- multi-camera refinement -----------------------------------------------------------------

def test_refine_root_world_beats_every_single_camera_candidate(hand, rig):
    t, poses = motion_poses(hand, seed=11, n=150)
    rng = np.random.default_rng(0)
    single_rot, single_pos, ref_rot, ref_pos, pri_rot, pri_pos, rms = [], [], [], [], [], [], []
    for x, p in zip(t, poses, strict=True):
        obs = {cid: ideal_observation(p, cam, hand, int(x), 0.3, rng) for cid, cam in rig.cameras.items()}
        if not all(DORSAL in o.markers for o in obs.values()):
            continue
        truth = pose_to_transform(p[3:6], p[0:3])
        worlds = [rig.cameras[cid].cam2world @ c.root2cam
                  for cid, o in obs.items() for c in root_candidates(o, rig.cameras[cid], hand)]
        # The best single-camera candidate, chosen by an oracle that knows the truth.
        single_rot.append(min(rot_deg(T, truth) for T in worlds))
        single_pos.append(min(pos_mm(T, truth) for T in worlds))
        rows = marker_observations(obs, rig.cameras, hand)
        start = worlds[int(np.argmin([multi_camera_rms_px(T, rows) for T in worlds]))]
        T, e = refine_root_world(start, obs, rig.cameras, hand)
        ref_rot.append(rot_deg(T, truth))
        ref_pos.append(pos_mm(T, truth))
        rms.append(e)
        Tp, _ = refine_root_world(start, obs, rig.cameras, hand, prior=RootPrior(truth))
        pri_rot.append(rot_deg(Tp, truth))
        pri_pos.append(pos_mm(Tp, truth))
    assert len(ref_rot) >= 40
    med = np.median
    assert med(ref_rot) < med(single_rot)
    assert med(ref_pos) < 0.5 * med(single_pos)
    assert med(ref_pos) < 1.5 and med(ref_rot) < 1.0
    assert 0.15 < med(rms) < 0.5  # about the 0.3 px corner noise
    assert med(pri_rot) < med(ref_rot)
    assert med(pri_pos) < med(ref_pos)


def test_refine_root_world_converges_to_the_truth_on_ideal_corners(hand, rig):
    _, poses = motion_poses(hand, seed=2, n=1)
    p = poses[0]
    obs = {cid: ideal_observation(p, cam, hand, T0_NS) for cid, cam in rig.cameras.items()}
    truth = pose_to_transform(p[3:6], p[0:3])
    start = make_transform(truth[:3, :3] @ rotvec_to_matrix(np.array([0.02, -0.03, 0.01])),
                           truth[:3, 3] + [0.004, -0.003, 0.006])
    rows = marker_observations(obs, rig.cameras, hand)
    assert multi_camera_rms_px(start, rows) > 1.0
    assert multi_camera_rms_px(truth, rows) < 1e-9
    T, rms = refine_root_world(start, obs, rig.cameras, hand, iterations=20)
    assert rms < 1e-3
    assert rot_deg(T, truth) < 1e-3 and pos_mm(T, truth) < 1e-3
    # No corners: the pose is returned unchanged with an infinite error.
    empty = {cid: ideal_observation(p, cam, hand, T0_NS, min_facing_cos=2.0)
             for cid, cam in rig.cameras.items()}
    T0, e0 = refine_root_world(start, empty, rig.cameras, hand)
    assert np.array_equal(T0, start) and e0 == float("inf")


def test_refine_root_world_kernel_matches_numpy(hand, rig):
    """The compiled refinement (common/root_kernel.py) against the numpy reference: the same
    pose to 1e-8 (the forward-difference Jacobian scales rounding by 1e6; measured up to
    1.2e-9 from these 1 deg / 4 mm starts) and corner RMS to 1e-7 px, with and without the
    prior, on one and on two cameras, one of them with every distortion term."""
    from common import root_kernel

    if not root_kernel.available():
        pytest.skip("numba kernel unavailable")
    t, poses = motion_poses(hand, seed=5, n=40)
    rng = np.random.default_rng(3)
    cams = dict(rig.cameras)
    every_term = np.array([-0.05, 0.01, 0.001, -0.002, 0.003, 0.01, 0.002, 0.001])
    cams["cam1"] = dataclasses.replace(cams["cam1"], dist=every_term)
    checked = 0
    for x, p in zip(t, poses, strict=True):
        obs = {cid: ideal_observation(p, cam, hand, int(x), 0.3, rng) for cid, cam in cams.items()}
        truth = pose_to_transform(p[3:6], p[0:3])
        start = make_transform(truth[:3, :3] @ rotvec_to_matrix(rng.normal(0.0, 0.02, 3)),
                               truth[:3, 3] + rng.normal(0.0, 0.004, 3))
        prior = RootPrior(make_transform(truth[:3, :3], truth[:3, 3] + [0.002, 0.0, -0.001]), 0.1, 0.01)
        for sub in (obs, {"cam1": obs["cam1"]}):
            if not any(o.markers for o in sub.values()):
                continue
            for pri in (None, prior):
                a = refine_root_world(start, sub, cams, hand, prior=pri)
                b = refine_root_world(start, sub, cams, hand, prior=pri, kernel="numpy")
                np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-8)
                assert abs(a[1] - b[1]) < 1e-7
                checked += 1
                moved = rot_deg(b[0], start)
                assert moved > 0.01  # the refinement did move the pose
    assert checked >= 80
    with pytest.raises(ValueError, match="kernel"):
        refine_root_world(start, obs, cams, hand, kernel="c")


def test_marker_corners_project_like_the_camera_model(hand, rig):
    """The stacked all-camera projection is CameraModel.project, whichever distortion terms the
    cameras use (here one camera with every term, one with k1, k2 only), NaN behind a camera."""
    cams = dict(rig.cameras)
    cams["cam0"] = dataclasses.replace(cams["cam0"], dist=np.array([-0.05, 0.01, 1e-3, -2e-3, 3e-3,
                                                                    0.01, -2e-3, 1e-3]))
    t, poses = motion_poses(hand, seed=11, n=40)
    checked = 0
    for x, p in zip(t, poses, strict=True):
        obs = {cid: ideal_observation(p, cam, hand, int(x)) for cid, cam in cams.items()}
        corners = marker_observations(obs, cams, hand)
        if not len(corners):
            continue
        truth = pose_to_transform(p[3:6], p[0:3])
        moved = truth @ pose_to_transform(np.array([0.02, -0.01, 0.0]), np.array([0.003, 0.0, 0.0]))
        T = np.stack([truth, moved])
        markers = [(cams[cid], hand.palm_markers[mid]) for cid, o in obs.items() for mid in o.markers]
        expected = [cam.project(transform_points(cam.world2cam @ T @ m.marker2root,
                                                 marker_corners_marker_frame(m.side_m)))
                    for cam, m in markers]
        np.testing.assert_allclose(corners.project(T), np.stack(expected, axis=1), atol=1e-9)
        assert multi_camera_rms_px(truth, corners) < 1e-9
        checked += 1
    assert checked >= 30
    seen_by = next(cid for cid, o in obs.items() if o.markers)
    behind = cams[seen_by].cam2world @ make_transform(np.eye(3), np.array([0.0, 0.0, -0.5]))
    assert np.isnan(corners.project(behind[None])).any()
    assert multi_camera_rms_px(behind, corners) == np.inf


def test_root_candidates_of_two_markers_in_one_camera(hand, rig):
    """Several markers of one camera are undistorted together; each gets its own candidates."""
    cam = rig.cameras["cam0"]
    _, poses = motion_poses(hand, seed=11, n=5)
    obs = ideal_observation(poses[0], cam, hand, T0_NS, noise_px=0.3, rng=np.random.default_rng(4))
    assert DORSAL in obs.markers
    other = next(m for m in hand.palm_markers if m != DORSAL)
    two = dataclasses.replace(obs, markers={DORSAL: obs.markers[DORSAL], other: obs.markers[DORSAL] + 2.0})
    cands = root_candidates(two, cam, hand)
    for mid in (DORSAL, other):
        alone = root_candidates(dataclasses.replace(obs, markers={mid: two.markers[mid]}), cam, hand)
        mine = [c for c in cands if c.marker_id == mid]
        assert [c.rank for c in mine] == [c.rank for c in alone] and alone
        for a, b in zip(mine, alone, strict=True):
            np.testing.assert_allclose(a.root2cam, b.root2cam, atol=1e-9)
            assert a.err_px == pytest.approx(b.err_px, rel=1e-6, abs=1e-9)


# --- root prediction ----------------------------------------------------------------------------

def test_predict_root_is_exact_on_constant_velocity_motion():
    w = np.array([0.3, -0.8, 0.5])  # rad/s, body frame
    v = np.array([0.05, -0.02, 0.03])  # m/s
    R0 = rotvec_to_matrix(np.array([0.4, 1.2, -0.7]))
    p0 = np.array([0.1, -0.2, 0.6])

    def pose_at(t_ns):
        s = t_ns / 1e9
        return make_transform(R0 @ rotvec_to_matrix(w * s), p0 + v * s)

    t0, t1 = 1_000_000_000, 1_033_333_333
    hist = [(t0, pose_at(t0)), (t1, pose_at(t1))]
    for t in (t1 + 33_333_333, t1 + 50_000_000, t1 + 99_999_999):
        assert np.allclose(predict_root(hist, t), pose_at(t), atol=1e-12)
    assert np.allclose(predict_root(hist, t1), pose_at(t1), atol=1e-12)
    assert predict_root([], t1) is None
    assert predict_root(hist[:1], t1 + 10**9) is hist[0][1]
    # Beyond 3 frame intervals (a long gap) it does not extrapolate.
    assert predict_root(hist, t1 + 4 * (t1 - t0)) is hist[1][1]
    assert predict_root([(t1, hist[1][1]), (t1, hist[0][1])], t1 + 10) is hist[0][1]


# --- fingers: rays, IK, triangulation ----------------------------------------------------------------

def test_triangulate_midpoint_is_exact_for_intersecting_rays():
    rng = np.random.default_rng(1)
    x = np.array([0.03, -0.02, 0.5])
    origins = rng.normal(0, 0.5, (4, 3))
    dirs = (x - origins) * rng.uniform(0.5, 2.0, (4, 1))  # not unit length
    p, gap = triangulate_midpoint(origins, dirs)
    assert np.allclose(p, x, atol=1e-12) and gap < 1e-12
    # Two skew rays: the midpoint of their common perpendicular, at half their distance each.
    p, gap = triangulate_midpoint(np.array([[0.0, 0.0, -0.01], [0.0, 0.0, 0.01]]),
                                  np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    assert np.allclose(p, 0.0, atol=1e-12) and gap == pytest.approx(0.01)


def ring_root(hand, f, angles) -> np.ndarray:
    pts = chain_points(angles, hand.base2root[f], hand.link_lengths_m[f], hand.ring_offsets_m[f])
    return pts[..., POINT_RING, :]


def ring_axis_distance_m(hand, f, angles) -> float:
    """Distance of the ring from the finger's abduction axis (the base frame's z): the IK's
    abduction is undetermined there."""
    q = invert_transform(hand.base2root[f]) @ np.r_[ring_root(hand, f, angles), 1.0]
    return float(np.hypot(q[0], q[1]))


def ray_cases(hand, rig, ik, step_m, seeds=(1, 2), n=24):
    """Per visible finger feature (ideal, noise-free, true root): (finger, true angles, the
    ray hypotheses of that finger)."""
    out = []
    for seed in seeds:
        t, poses = motion_poses(hand, seed=seed, n=n, stride=71)
        for x, p in zip(t, poses, strict=True):
            p = coupled(p, hand)
            for cam in rig.cameras.values():
                obs = ideal_observation(p, cam, hand, int(x))
                b = ray_bundle(obs, cam.pixels_to_rays(obs.tip_centers_px), root2cam_of(p, cam))
                h = ray_hypotheses(ik, [b], step_m=step_m)
                assert np.all(h.source == SOURCE_RAY)
                for f in np.argmax(obs.tip_probs, axis=1):
                    sel = h.finger == f
                    out.append((int(f), p[6 + 4 * f: 10 + 4 * f], h.angles_rad[sel]))
    return out


def test_ray_hypotheses_contain_the_true_finger_angles(hand, rig, ik):
    """The claim "a hypothesis within 0.05 rad of the truth for every visible finger" checked on
    GloveMotion postures with the exact coupling (index..little), ideal features, the true root.
    It holds at a fine (0.25 mm) ray step where the finger is bent (PIP >= 0.2) and its ring is
    >= 3 mm off the abduction axis: max 0.021 rad here (0.014 rad over 12,000 features). Near the
    straight finger the ring's distance from the MCP is flat in PIP, so the step's 0.1 mm leave up
    to ~0.09 rad; on the abduction axis the abduction is undetermined. Overall 99.2 % within
    0.05 rad. At the default 2 mm step it does not hold: median 0.015, 90th percentile 0.05,
    max 0.15 rad here (0.25 rad over 12,000 features), so the tracker's local search matters."""
    cases = ray_cases(hand, rig, ik, step_m=0.00025)
    errs, well = [], []
    for f, truth, hyps in cases:
        if f == 0:
            continue
        e = np.abs(hyps - truth).max(axis=1).min() if len(hyps) else np.inf
        errs.append(e)
        if truth[2] >= 0.2 and ring_axis_distance_m(hand, f, truth) >= 0.003:
            well.append(e)
    errs, well = np.array(errs), np.array(well)
    assert len(well) >= 100
    assert well.max() < 0.05, f"worst well-conditioned finger {well.max():.4f} rad"
    assert np.mean(errs <= 0.05) > 0.98
    assert np.median(errs) < 0.005


def test_ray_hypotheses_reach_every_visible_ring_at_the_default_step(hand, rig, ik):
    """At the 2 mm step some hypothesis puts the ring within one step (plus the IK's tolerance)
    of the true ring, thumb included (the thumb's 4 DOF are not identifiable from its ring alone,
    so only the ring position is checked). Half a step would hold inside the segment, but the
    samples start at the segment's near end and stop short of its far end, where a straight
    finger's ring lies when it is at full reach (measured: fingers up to 1.47 mm, the thumb
    1.80 mm with its 1 mm IK tolerance; median 0.4-0.5 mm)."""
    step = 0.002
    cases = ray_cases(hand, rig, ik, step_m=step)
    dist, ang = [], []
    for f, truth, hyps in cases:
        if f != 0 and ring_axis_distance_m(hand, f, truth) < 0.003:
            continue  # abduction singularity: samples next to the truth may be rejected
        assert len(hyps), f"finger {f}: no hypothesis at all"
        d = np.linalg.norm(ring_root(hand, f, hyps) - ring_root(hand, f, truth), axis=1).min()
        tol = ik.thumb.tolerance_m if f == 0 else ik.fingers.tolerance_m
        assert d <= step + tol + 1e-9, f"finger {f}: nearest ring {1000 * d:.2f} mm"
        dist.append(d)
        if f:
            ang.append(np.abs(hyps - truth).max(axis=1).min())
    assert len(dist) >= 200
    assert np.median(dist) < 0.6 * step
    assert np.median(ang) < 0.03


def test_ray_hypotheses_respect_min_prob_and_extra_targets(hand, rig, ik):
    _, poses = motion_poses(hand, seed=3, n=1)
    p = coupled(poses[0], hand)
    cam = rig.cameras["cam1"]
    obs = ideal_observation(p, cam, hand, T0_NS)
    rays = cam.pixels_to_rays(obs.tip_centers_px)
    b = ray_bundle(obs, rays, root2cam_of(p, cam))
    weak = RayBundle(b.origin_root_m, b.dirs_root, 0.1 * b.probs)
    assert len(ray_hypotheses(ik, [weak], min_prob=0.15)) == 0
    assert len(ray_hypotheses(ik, [weak], min_prob=0.05)) == len(ray_hypotheses(ik, [b]))
    assert len(ray_hypotheses(ik, [])) == 0
    # Exact targets (e.g. triangulated rings) solve to the true angles: the coupled IK is exact.
    fingers = p[6:].reshape(5, 4)
    extra = {f: ring_root(hand, f, fingers[f])[None] for f in range(1, 5)}
    h = ray_hypotheses(ik, [], extra_targets=extra)
    assert sorted(h.finger.tolist()) == [1, 2, 3, 4]
    assert np.all(h.source == SOURCE_TRIANGULATED)
    for f, a in zip(h.finger, h.angles_rad, strict=True):
        assert np.allclose(a, fingers[f], atol=1e-6)


def test_triangulated_targets_recover_the_rings_seen_twice(hand, rig):
    t, poses = motion_poses(hand, seed=4, n=10, stride=97)
    found, found_skewed = 0, 0
    cam0 = rig.cameras["cam0"]
    for x, p in zip(t, poses, strict=True):
        in_root = p.copy()
        in_root[0:6] = 0.0
        rings_root = forward_kinematics(in_root, hand).ring_m
        bundles = []
        for cam in rig.cameras.values():
            obs = ideal_observation(p, cam, hand, int(x))
            bundles.append(ray_bundle(obs, cam.pixels_to_rays(obs.tip_centers_px), root2cam_of(p, cam)))
        tri = triangulated_targets(bundles)
        for f, pt in tri.items():
            assert pt.shape == (1, 3)
            assert np.linalg.norm(pt[0] - rings_root[f]) < 1e-6
            found += 1
        assert triangulated_targets(bundles[:1]) == {}  # one camera alone cannot triangulate
        # A 2 cm root error in one camera pulls its rays away from the other camera's.
        bad_root = root2cam_of(p, cam0) @ make_transform(np.eye(3), np.array([0.0, 0.02, 0.0]))
        obs0 = ideal_observation(p, cam0, hand, int(x))
        skewed = [ray_bundle(obs0, cam0.pixels_to_rays(obs0.tip_centers_px), bad_root), bundles[1]]
        found_skewed += len(triangulated_targets(skewed, max_ray_gap_m=0.004))
    assert found >= 40
    assert found_skewed < 0.5 * found


def test_compiled_triangulation_matches_numpy_reference():
    """common/triangulation_kernel.py against triangulated_targets(kernel='numpy'): the same
    fingers and points to 1e-12 m, on noisy rays of 2-4 cameras with mixed class probabilities
    (features below min_prob, ties, cameras without features, gaps either side of the limit)."""
    from common import hypotheses, triangulation_kernel

    if not triangulation_kernel.available():
        pytest.skip(f"compiled loops off: {triangulation_kernel._LOADER.error}")
    rng = np.random.default_rng(15)
    points = 0
    for trial in range(300):
        n_cams = 2 + trial % 3
        rings = rng.uniform(-0.1, 0.1, (5, 3))
        bundles = []
        for c in range(n_cams):
            origin = rng.normal(size=3) * 0.5 + np.array([0.0, 0.0, -0.6])
            n = int(rng.integers(0, 8)) if c else int(rng.integers(1, 8))
            finger = rng.integers(0, 5, n)
            noise = rng.normal(scale=rng.choice([1e-4, 3e-3, 1e-2]), size=(n, 3))
            dirs = (rings[finger] + noise - origin) * rng.uniform(0.5, 2.0, (n, 1))
            probs = rng.choice([0.0, 0.3, 0.5, 0.9, 1.0], size=(n, 5))
            bundles.append(hypotheses.RayBundle(origin, dirs, probs))
        got = hypotheses.triangulated_targets(bundles)
        want = hypotheses.triangulated_targets(bundles, kernel="numpy")
        assert sorted(got) == sorted(want)
        for f, pt in want.items():
            assert got[f].shape == (1, 3)
            np.testing.assert_allclose(got[f], pt, rtol=0, atol=1e-12)
            points += 1
    assert points >= 200


def test_multi_camera_rms_kernel_matches_numpy(hand, rig):
    """The compiled corner RMS (common/root_kernel.py) against multi_camera_rms_px(kernel=
    'numpy'): to 1e-9 px on batches of perturbed poses, one and two cameras, every distortion
    term, and inf where a pose puts the marker behind a camera."""
    from common import root_kernel

    if not root_kernel.available():
        pytest.skip("numba kernel unavailable")
    t, poses = motion_poses(hand, seed=6, n=30)
    rng = np.random.default_rng(4)
    cams = dict(rig.cameras)
    cams["cam1"] = dataclasses.replace(cams["cam1"], dist=np.array([-0.05, 0.01, 0.001, -0.002, 0.003, 0.01,
                                                                      0.002, 0.001]))
    checked, behind = 0, 0
    for x, p in zip(t, poses, strict=True):
        obs = {cid: ideal_observation(p, cam, hand, int(x), 0.3, rng) for cid, cam in cams.items()}
        truth = pose_to_transform(p[3:6], p[0:3])
        batch = np.stack([truth] + [make_transform(truth[:3, :3] @ rotvec_to_matrix(rng.normal(0.0, 0.05, 3)),
                                                   truth[:3, 3] + rng.normal(0.0, 0.01, 3)) for _ in range(5)]
                         + [make_transform(np.eye(3), np.array([0.0, 0.0, 50.0]))])  # far behind cam0/cam1
        for sub in (obs, {"cam1": obs["cam1"]}):
            corners = marker_observations(sub, cams, hand)
            if not len(corners):
                continue
            a = multi_camera_rms_px(batch, corners)
            b = multi_camera_rms_px(batch, corners, kernel="numpy")
            assert a.shape == b.shape == (7,)
            assert np.array_equal(np.isinf(a), np.isinf(b))
            behind += int(np.isinf(b[-1]))
            np.testing.assert_allclose(a[np.isfinite(b)], b[np.isfinite(b)], rtol=1e-12, atol=1e-9)
            assert multi_camera_rms_px(batch[2], corners) == pytest.approx(float(b[2]), abs=1e-9)
            checked += 1
    assert checked >= 30 and behind == checked
