"""The compiled projection and routing of a multi-hand rig (common/hands_kernel.py) against
their numpy references, the occluder's painted-cell boxes, and the rasters drawn only when a
ring needs them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common import hands_kernel
from common.geometry import pose_to_transform
from common.hand_model import load_default_hand
from common.kinematics import POINT_RING, finger_points_root
from common.obs_model import CameraEvidence, ObservationModel, load_default_prior
from common.observation import ideal_observation
from common.occluders import (
    DEPTH_MARGIN_M,
    camera_args,
    hand_occluder,
    hand_points_root,
    hidden_kernel,
    hidden_rings_compiled,
    project_hand,
)
from common.rig import default_sim_rig_path, load_rig
from services.eval.hands_eval import merge_observations, two_hand_poses
from services.fusion.hands import MultiHandTracker, _hand_constants
from services.fusion.tracker import Mode, Tracker, TrackerConfig

pytestmark = pytest.mark.skipif(hands_kernel._load() is None, reason="numba not available")

DIST = np.array([-0.2, 0.05, 0.001, -0.002, 0.01, 0.0, 0.0, 0.0])  # a real lens's distortion


@pytest.fixture(scope="module")
def setup():
    hands = [load_default_hand("right"), load_default_hand("left")]
    rig = load_rig(default_sim_rig_path())
    t_ns, truths = two_hand_poses(hands, 7, 30)
    return hands, rig, t_ns, truths


def _random_pose(rng, hand, depth_m):
    """Fingers within their limits, a random root rotation, the root `depth_m` ahead."""
    fingers = rng.uniform(hand.limits_rad[..., 0], hand.limits_rad[..., 1])  # (5, 4)
    T = pose_to_transform(rng.normal(size=3), np.r_[rng.uniform(-0.15, 0.15, 2), depth_m])
    return fingers, T


def test_compiled_projection_matches_project_hand(setup):
    hands, rig, _, _ = setup
    project, _ = hands_kernel._load()
    rng = np.random.default_rng(5)
    for cam in (rig.cameras["cam0"], replace(rig.cameras["cam1"], dist=DIST)):
        shape = (-(-cam.height_px // 4), -(-cam.width_px // 4))
        for k in range(60):
            hand = hands[k % 2]
            # some roots a few cm from the camera's plane: points behind it, huge pixels
            depth_m = rng.choice([rng.uniform(0.3, 1.2), rng.uniform(-0.05, 0.08)])
            fingers, T = _random_pose(rng, hand, depth_m)
            ring_ref = finger_points_root(fingers, hand)[:, POINT_RING]
            ref = project_hand(hand, T, None, cam, points_root=np.concatenate(
                [hand_points_root(hand, fingers), ring_ref]))
            ring, row, out = np.empty((5, 3)), np.zeros(hands_kernel.ROW), hands_kernel.projection_buffers()
            project(fingers.reshape(20), *_hand_constants(hand), T, camera_args(cam), 4, shape[0], shape[1],
                    ring, row, *out)
            q, z, ok, width, cells = out
            assert np.allclose(ring, ring_ref, rtol=0, atol=1e-12)
            assert np.array_equal(q, ref.q) and np.array_equal(ok, ref.ok)
            assert np.array_equal(width, ref.width) and np.array_equal(cells, ref.cells)
            assert np.allclose(z, ref.z_m, rtol=1e-12, atol=1e-12)
            assert np.allclose(row[15:19], ref.box_px, rtol=1e-12, atol=1e-9)
            assert row[19] == pytest.approx(ref.min_depth_m, rel=1e-12) and row[20] == 1.0
            ring_px = row[0:10].reshape(5, 2)
            assert np.array_equal(np.isnan(ring_px), np.isnan(ref.extra_px))
            assert np.allclose(ring_px, ref.extra_px, rtol=1e-12, atol=1e-8, equal_nan=True)


def test_painted_cells_hold_every_drawn_cell(setup):
    hands, rig, _, _ = setup
    cam = replace(rig.cameras["cam0"], dist=DIST)
    rng = np.random.default_rng(11)
    drawn = 0
    for k in range(80):
        fingers, T = _random_pose(rng, hands[k % 2], rng.uniform(0.15, 1.5))
        raster = hand_occluder(hands[k % 2], T, fingers, cam)
        iy, ix = np.nonzero(np.isfinite(raster.depth_m))
        drawn += len(ix)
        c = raster.cells  # (6, 4)
        inside = ((ix[:, None] >= c[:, 0]) & (ix[:, None] <= c[:, 2]) & (iy[:, None] >= c[:, 1])
                  & (iy[:, None] <= c[:, 3])).any(axis=1)
        assert inside.all(), (k, np.c_[ix, iy][~inside][:5], c)
    assert drawn > 10000  # the hands were drawn at all


def test_a_raster_is_drawn_only_when_a_ring_falls_on_its_cells(setup):
    hands, rig, t_ns, truths = setup
    cam = rig.cameras["cam0"]
    hand, pose = hands[0], truths[0][0]
    T_a = cam.world2cam @ pose_to_transform(pose[3:6], pose[0:3])
    T_b = T_a.copy()
    T_b[:3, 3] *= 1.0 - 0.12 / np.linalg.norm(T_a[:3, 3])  # hand B 12 cm nearer, on the same line of sight
    ring = np.ascontiguousarray(hand.base2root[:, :3, 3])  # A's MCPs: behind B's palm
    kernel = hidden_kernel()
    far = hand_occluder(hand, T_b, pose[6:].reshape(5, 4), cam)
    aside = ring + np.array([0.0, 0.0, 0.5])  # the same rings half a metre aside: on no painted cell
    count = np.zeros(5)
    hidden_rings_compiled(kernel, aside, T_a, cam, far, hand, count)
    assert not far.drawn and count.sum() == 0
    hidden_rings_compiled(kernel, ring, T_a, cam, far, hand, count)
    assert far.drawn and count.sum() >= 1
    # the numpy count (ObservationModel's reference) on a fresh raster agrees
    model = ObservationModel(hand, kernel="numpy")
    fresh = hand_occluder(hand, T_b, pose[6:].reshape(5, 4), cam)
    obs = replace(ideal_observation(pose, cam, hand, 0), occluder=fresh)
    points = np.zeros((5, 5, 3))
    points[:, POINT_RING] = ring
    assert np.array_equal(model._hidden_by_others([CameraEvidence.build(cam, T_a, obs)], points), count)
    ring_cam = ring @ T_a[:3, :3].T + T_a[:3, 3]
    assert far.hides(cam.project(ring_cam), ring_cam[:, 2], DEPTH_MARGIN_M).sum() >= 3  # behind B's palm


def _trackers(hands, prior, kernel):
    config = TrackerConfig(mode=Mode.TYPE2, reference_cam="cam0")
    return MultiHandTracker(hands, [Tracker(h, ObservationModel(h, prior=prior), config) for h in hands],
                            kernel=kernel)


def test_compiled_two_hand_step_matches_numpy(setup):
    hands, rig, t_ns, truths = setup
    prior = load_default_prior()
    cams = dict(rig.cameras)
    rng = np.random.default_rng(3)
    feats = {cid: [merge_observations([ideal_observation(truths[i][k], cam, hands[i], int(t_ns[k]), 0.3, rng)
                                       for i in range(2)]) for k in range(len(t_ns))]
             for cid, cam in cams.items()}
    runs = {kernel: _trackers(hands, prior, kernel) for kernel in ("auto", "numpy")}
    routed = {kernel: [] for kernel in runs}
    shared_rays = []
    for kernel, multi in runs.items():
        for i, hook in enumerate(multi._hooks):
            def record(obs, root2cam, cameras, hook=hook, out=routed[kernel], i=i):
                r = hook(obs, root2cam, cameras)
                out.append((i, r))
                record.tip_rays = getattr(hook, "tip_rays", {})  # the tracker reads them from its hook
                for cid, rays in record.tip_rays.items():  # shared by the hands: the routed candidates' own
                    assert np.array_equal(rays, cameras[cid].pixels_to_rays(r[cid].tip_centers_px))
                    shared_rays.append(cid)
                return r
            multi._hooks[i] = record
    assert runs["auto"]._kernels is not None and runs["numpy"]._kernels is None
    occluded = 0
    for k in range(len(t_ns)):
        obs = {c: feats[c][k] for c in cams}
        res = {kernel: m.step(int(t_ns[k]), obs, cams) for kernel, m in runs.items()}
        for a, b in zip(res["auto"], res["numpy"], strict=True):
            assert a.status == b.status and np.allclose(a.pose, b.pose, rtol=0, atol=1e-9)
        for i in range(2):
            pa, pn = runs["auto"]._proj[i], runs["numpy"]._proj[i]
            assert pa.keys() == pn.keys()
            for cid in pa:
                assert np.array_equal(pa[cid].q, pn[cid].q) and np.array_equal(pa[cid].cells, pn[cid].cells)
                assert np.allclose(pa[cid].box_px, pn[cid].box_px, rtol=1e-12)
    assert len(routed["auto"]) == len(routed["numpy"]) == 2 * len(t_ns)
    for (i, ra), (j, rn) in zip(routed["auto"], routed["numpy"], strict=True):
        assert i == j and ra.keys() == rn.keys()
        for cid in ra:
            a, n = ra[cid], rn[cid]
            assert np.allclose(a.tip_centers_px, n.tip_centers_px, rtol=0, atol=0)
            assert np.array_equal(a.tip_probs, n.tip_probs) and np.array_equal(a.tip_areas_px, n.tip_areas_px,
                                                                             equal_nan=True)
            assert (a.occluder is None) == (n.occluder is None)
            if a.occluder is not None:
                occluded += 1
                assert a.occluder.min_depth_m == pytest.approx(n.occluder.min_depth_m, rel=1e-12)
    assert occluded > len(t_ns)  # the gloves side by side hide each other in most images
    assert len(shared_rays) > len(t_ns)  # the compiled router hands its rays to the trackers
