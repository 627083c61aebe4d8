"""Several hands in one rig (issue 19): one tracker per hand, features routed to their hand.

- **Markers** go to the hand whose hand file has their id (ids are unique across the rig's
  hands, `check_hands`).
- **Fingertip candidates** are shared: each camera's candidates are offered to every hand.
  Once a hand's root is known this frame (its markers, or its prediction), a candidate is
  that hand's for finger f when it lies in the projection of finger f's *reach sphere* (the
  sphere around the finger's MCP / CMC base that holds every ring position the joint limits
  allow, plus REACH_MARGIN_M); its class probability for the hand's other fingers, whose
  reach it is outside, is set to 0, and a candidate with none left is not the hand's. A
  candidate in the reach of both hands goes to both, scored by each hand's own model: when
  two rings of the same colour fall in one finger's reach, the finger's hypotheses are
  generated from both and the observation model (tip, silhouette, edge, prediction and
  prior terms) chooses; nothing forbids both hands from explaining one candidate -- except
  where the other hand's ring of that finger (its latest estimate) is at the candidate and
  this hand's own ring (its last posture) far from it (EXPLAINED_M, OWN_FAR_M,
  EXPLAINED_RATIO): the candidate is then not this finger's (no hypotheses spent on it).
- **Occlusion across hands**: when hand A is scored on a camera, every other hand B (its
  estimate of this frame if B was tracked before A in this frame set, else B's last one) is
  drawn into a depth raster (common/occluders.py) and A's rings hidden behind it are not
  charged as missed by the tip term.
  Another hand is drawn only on the cameras where it can hide part of A: its image box meets
  A's reach discs of this frame and its nearest part is nearer than A's farthest reach.
- **Cost**: each hand runs its own tracker once per frame set on the candidates of its reach,
  and each hand is projected once per camera and frame set (drawn at most once, and only when
  a ring of another hand's hypothesis falls on a cell it paints), so the cost grows linearly
  with the hands. The projection and the routing run as compiled loops, one call per hand and
  camera (common/hands_kernel.py); the numpy functions here are their reference
  (`MultiHandTracker(kernel="numpy")`, or HANDTRACK_KERNEL=numpy). The compiled router also
  hands each tracker its candidates' rays, undistorted once per camera and frame set for all
  hands (`tip_rays`).

Pure computation and state (no transport), like the tracker.
"""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np

from common import hands_kernel
from common.camera import CameraModel
from common.hand_model import HandModel
from common.hand_model import check_hands as check_hand_models
from common.kernel_loader import compiled_loops
from common.kinematics import POINT_RING, finger_points_root
from common.observation import CameraObservation
from common.occluders import (
    OCCLUDER_SCALE,
    HandProjection,
    OccluderRaster,
    camera_args,
    palm_corners_root,
    project_hand,
    project_px,
)
from services.fusion.tracker import Status, Tracker, TrackResult

# Added to each finger's reach: the root estimate's error (a few mm on rendered type2) and
# the ring blob centre's offset from the ring's axis point (up to the ring radius, ~9 mm).
REACH_MARGIN_M = 0.015
# A candidate in the reach of two hands is not hand A's finger f when hand B's ring f (B's
# latest estimate) projects within EXPLAINED_M of it, and A's ring f (A's last posture on
# this frame's root) at least OWN_FAR_M and EXPLAINED_RATIO times further: B explains it, A
# would only spend hypotheses on it. A ring moves < 1.5 cm between frames at 30 fps in the
# sim's motions (fingertip speed < 0.45 m/s), and two rings of one hand are > 1.5 cm apart.
# (Defined in common/hands_kernel.py, whose compiled gate has them built in.)
EXPLAINED_M, OWN_FAR_M = hands_kernel.EXPLAINED_M, hands_kernel.OWN_FAR_M
EXPLAINED_RATIO = hands_kernel.EXPLAINED_RATIO


def hand_id_of(hand: HandModel) -> str:
    """The hand's id in the rig (its hand file's `hand_id`, by default its side)."""
    return hand.hand_id


def check_hands(hands: list[HandModel]) -> list[str]:
    """The hands' ids; ConfigError (a ValueError) if two hands share an id or a palm-marker id."""
    check_hand_models(hands)
    return [hand_id_of(h) for h in hands]


def reach_spheres(hand: HandModel, margin_m: float = REACH_MARGIN_M) -> tuple[np.ndarray, np.ndarray]:
    """Per finger, the centre (5, 3) (its base joint, root frame) and radius (5,) (m) of the
    sphere that holds every ring position: the base-to-ring chain fully stretched, plus margin."""
    centres = hand.base2root[:, :3, 3]
    radii = hand.link_lengths_m[:, 0] + hand.link_lengths_m[:, 1] + hand.ring_offsets_m + margin_m
    return centres, radii


def projected_reach(centres_root: np.ndarray, radii_m: np.ndarray, root2cam: np.ndarray,
                    cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Discs (centre (5, 2) px, radius (5,) px) that contain the spheres' projections; inf
    radius where a sphere reaches the camera's plane. Bound: a point c + d, |d| <= r, projects
    within f r (1 + |c_xy| / c_z) / (c_z - r) of c's projection (distortion: in the margin)."""
    c = centres_root @ root2cam[:3, :3].T + root2cam[:3, 3]  # (5, 3) camera frame
    z = c[:, 2]
    centre_px = project_px(cam, np.where((z > 1e-3)[:, None], c, np.array([0.0, 0.0, 1.0])))
    return centre_px, _reach_radius_px(c, radii_m, cam)


def _reach_radius_px(c_cam: np.ndarray, radii_m: np.ndarray, cam: CameraModel) -> np.ndarray:
    """`projected_reach`'s radii from the spheres' centres in the camera frame (5, 3)."""
    z = c_cam[:, 2]
    near = z - radii_m
    with np.errstate(divide="ignore", invalid="ignore"):
        radius_px = cam.fx * radii_m * (1.0 + np.sqrt(c_cam[:, 0] ** 2 + c_cam[:, 1] ** 2) / z) / near
    return np.where(near > 1e-3, radius_px, np.inf)


def route_tips(obs: CameraObservation, centres_root: np.ndarray, radii_m: np.ndarray,
               root2cam: np.ndarray, cam: CameraModel, reach_px: tuple[np.ndarray, np.ndarray] | None = None,
               explained=None, occluder: OccluderRaster | None = None) -> CameraObservation:
    """The candidates of `obs` that belong to the hand at `root2cam` (module docstring), with
    their class probabilities of the fingers whose reach they are outside set to 0.
    `reach_px`: `projected_reach` of the same, if already computed; `explained(tip_centers_px)
    -> (n, 5) bool`: (candidate, finger) pairs another hand explains (`explained_by_other`),
    set to 0 too; `occluder`: set as the observation's occluder (one copy of `obs`)."""
    if obs.n_tips == 0:
        return obs if occluder is None else replace(obs, occluder=occluder)
    centre_px, radius_px = reach_px or projected_reach(centres_root, radii_m, root2cam, cam)
    d2 = np.sum((obs.tip_centers_px[:, None, :] - centre_px[None]) ** 2, axis=-1)  # (n, 5)
    inside = d2 <= np.square(radius_px)[None]
    if explained is not None:
        inside &= ~explained(obs.tip_centers_px)
    probs = np.where(inside, obs.tip_probs, 0.0)
    keep = np.any(probs > 0.0, axis=1)
    extra = {} if occluder is None else {"occluder": occluder}
    return replace(obs, tip_centers_px=obs.tip_centers_px[keep], tip_probs=probs[keep],
                   tip_areas_px=obs.tip_areas_px[keep], **extra)


def explained_by_other(tips_px: np.ndarray, own_ring_px: np.ndarray, own_px_per_m: np.ndarray,
                       other_ring_px: np.ndarray, other_px_per_m: np.ndarray) -> np.ndarray:
    """(n, 5) bool: candidate n (tips_px (n, 2)) lies at the other hand's ring f
    (`other_ring_px` (5, 2), within EXPLAINED_M) and far from this hand's ring f (`own_ring_px`,
    beyond OWN_FAR_M and EXPLAINED_RATIO x the other's distance); `*_px_per_m` (5,): fx / depth
    of each ring. NaN rings (behind the camera) explain nothing."""
    d_other = np.linalg.norm(tips_px[:, None, :] - other_ring_px[None], axis=-1)  # (n, 5)
    d_own = np.linalg.norm(tips_px[:, None, :] - own_ring_px[None], axis=-1)
    with np.errstate(invalid="ignore"):
        return ((d_other <= EXPLAINED_M * other_px_per_m) & (d_own >= OWN_FAR_M * own_px_per_m)
                & (d_own >= EXPLAINED_RATIO * d_other))


# CameraObservation has only init fields and no __post_init__: a copy with changes is its
# __dict__ copied and updated, 1/8 of dataclasses.replace's cost (18 vs 2 us, loaded machine).
_OBS_PLAIN = (all(f.init for f in fields(CameraObservation))
              and not hasattr(CameraObservation, "__post_init__"))


def _with(obs: CameraObservation, **changes) -> CameraObservation:
    """`replace(obs, **changes)` without its per-field checks: a copy of the (frozen) instance's
    fields, as copy.copy makes it, with the changes."""
    if not _OBS_PLAIN or type(obs) is not CameraObservation:  # pragma: no cover - no such field today
        return replace(obs, **changes)
    new = object.__new__(CameraObservation)
    d = new.__dict__
    d.update(obs.__dict__)
    d.update(changes)
    return new


def markers_of(obs: CameraObservation, marker_ids: frozenset[int]) -> CameraObservation:
    """`obs` with the palm markers of one hand only."""
    if all(m in marker_ids for m in obs.markers):
        return obs
    return _with(obs, markers={m: c for m, c in obs.markers.items() if m in marker_ids})


def _f64(a: np.ndarray) -> np.ndarray:
    """`a` as a C-contiguous float64 array (no copy if it is one)."""
    return a if a.dtype == np.float64 and a.flags.c_contiguous else np.ascontiguousarray(a, np.float64)


_NO_RINGS = np.zeros((5, 3))  # the compiled route's own rings when the hand has none yet


class MultiHandTracker:
    """One `Tracker` per hand; `step` tracks every hand on one frame set (in hand order)."""

    def __init__(self, hands: list[HandModel], trackers: list[Tracker], kernel: str = "auto"):
        """`kernel`: "auto" uses the compiled projection and routing when available, "numpy"
        the reference."""
        if not hands or len(hands) != len(trackers):
            raise ValueError(f"expected one tracker per hand, got {len(hands)} hands and "
                             f"{len(trackers)} trackers")
        self.ids = check_hands(hands)
        self.hands, self.trackers = list(hands), list(trackers)
        self._marker_ids = [frozenset(h.palm_markers) for h in hands]
        self._reach = [reach_spheres(h) for h in hands]
        # Per hand, its projection per camera from its latest estimate (for the other hands),
        # and its rings there: ((5, 2) px, (5,) fx / depth).
        self._proj: list[dict[str, HandProjection]] = [{} for _ in hands]
        self._rings: list[dict[str, tuple[np.ndarray, np.ndarray]]] = [{} for _ in hands]
        self._ring_root: list[np.ndarray | None] = [None] * len(hands)  # (5, 3) at its last posture
        self.counters = [{"poses": 0, "tracking": 0, "predicted": 0, "lost": 0} for _ in hands]
        self.last_status: list[Status | None] = [None] * len(hands)
        # Compiled projection and routing (common/hands_kernel.py), None: the numpy reference.
        self._kernels = compiled_loops(kernel, "hands_kernel")
        # Per camera, every hand's state row for the others (hands_kernel.ROW), compiled path.
        self._state: dict[str, np.ndarray] = {}
        self._consts = [_hand_constants(h) for h in hands]
        self._reach4 = [np.ascontiguousarray(np.c_[c, r]) for c, r in self._reach]
        self._hooks = [self._router(i) for i in range(len(hands))]
        # Per camera, the rays of its candidates this frame set, shared by the hands' trackers
        # (`_rays`): (candidate pixels, camera, rays (n, 3)).
        self._tip_rays: dict[str, tuple[np.ndarray, CameraModel, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.hands)

    def forget_camera(self, cam_id: str) -> None:
        for tracker, proj, rings in zip(self.trackers, self._proj, self._rings, strict=True):
            tracker.forget_camera(cam_id)
            proj.pop(cam_id, None)
            rings.pop(cam_id, None)
        self._state.pop(cam_id, None)
        self._tip_rays.pop(cam_id, None)

    def _cam_state(self, cam_id: str) -> np.ndarray:
        state = self._state.get(cam_id)
        if state is None:
            state = self._state[cam_id] = np.zeros((len(self.hands), hands_kernel.ROW))
        return state

    def _router_compiled(self, i: int):
        """`_router`, one compiled call per camera (hands_kernel._route_loop)."""
        route = self._kernels[1]
        reach = self._reach4[i]
        occ = np.empty(len(self.hands), np.int64)

        def hook(observations, root2cam, cameras):
            out = {}
            hook.tip_rays = rays_out = {}
            own = self._ring_root[i]
            own_a, has_own = (_NO_RINGS, False) if own is None else (own, True)
            for cid, o in observations.items():
                T = root2cam.get(cid)
                if T is None:
                    out[cid] = o
                    continue
                n = len(o.tip_centers_px)
                tips, probs, areas = np.empty((n, 2)), np.empty((n, 5)), np.empty(n)
                index = np.empty(n, np.int64)  # the kept candidates' rows in o
                kept, n_occ = route(_f64(o.tip_centers_px), _f64(o.tip_probs), _f64(o.tip_areas_px), reach,
                                    _f64(T), camera_args(cameras[cid]), own_a, has_own, self._cam_state(cid),
                                    i, tips, probs, areas, index, occ)
                occluder = None
                for k in range(n_occ):
                    r = self._proj[occ[k]][cid].raster()
                    occluder = r if occluder is None else occluder.merged(r)
                if n == 0:
                    out[cid] = o if occluder is None else _with(o, occluder=occluder)
                else:
                    out[cid] = _with(o, tip_centers_px=tips[:kept], tip_probs=probs[:kept],
                                     tip_areas_px=areas[:kept], occluder=occluder)
                    if kept:
                        rays_out[cid] = self._rays(cid, o.tip_centers_px, cameras[cid])[index[:kept]]
            return out
        hook.tip_rays = {}
        return hook

    def _rays(self, cam_id: str, tips_px: np.ndarray, cam: CameraModel) -> np.ndarray:
        """Unit rays (n, 3) of a camera's candidates (the frame set's, before routing), computed
        once per frame set for all hands (kept for the same array and camera, this step only)."""
        hit = self._tip_rays.get(cam_id)
        if hit is None or hit[0] is not tips_px or hit[1] is not cam:
            hit = self._tip_rays[cam_id] = (tips_px, cam, cam.pixels_to_rays(tips_px))
        return hit[2]

    def _router(self, i: int):
        """Hand i's hook, run once its root is known: its candidates per camera (route_tips),
        and the other hands as occluders where they can hide it (`_occluder`)."""
        if self._kernels is not None:
            return self._router_compiled(i)
        centres, radii = self._reach[i]

        def route(observations, root2cam, cameras):
            out = {}
            own_rings = self._ring_root[i]  # this hand's rings at its last posture, root frame
            for cid, o in observations.items():
                if cid not in root2cam:
                    out[cid] = o
                    continue
                T, cam = root2cam[cid], cameras[cid]
                others = [r[cid] for j, r in enumerate(self._rings) if j != i and cid in r]
                gate = bool(others) and o.n_tips > 0 and own_rings is not None
                # reach centres (and this hand's rings, for the gate) projected in one call
                pts = np.concatenate([centres, own_rings]) if gate else centres
                c = pts @ T[:3, :3].T + T[:3, 3]
                z = c[:, 2]
                px = project_px(cam, np.where((z > 1e-3)[:, None], c, np.array([0.0, 0.0, 1.0])))
                reach_px = (px[:5], _reach_radius_px(c[:5], radii, cam))
                far_m = float(np.max(z[:5] + radii))
                explained = None
                if gate:
                    own_px = np.where((z[5:] > 1e-3)[:, None], px[5:], np.nan)
                    own = (own_px, cam.fx / np.maximum(z[5:], 1e-6))

                    def explained(tips_px, own=own, others=others):
                        hit = np.zeros((len(tips_px), 5), bool)
                        for ring_px, px_per_m in others:
                            hit |= explained_by_other(tips_px, own[0], own[1], ring_px, px_per_m)
                        return hit
                occ = self._occluder(i, cid, reach_px, far_m)
                out[cid] = route_tips(o, centres, radii, T, cam, reach_px, explained, occ)
            return out
        return route

    def _occluder(self, i: int, cam_id: str, reach_px: tuple[np.ndarray, np.ndarray],
                  far_m: float) -> OccluderRaster | None:
        """The other hands' raster on one camera, from those that can hide part of hand i: their
        image box meets hand i's reach discs this frame (`reach_px`), and their nearest part is
        nearer than hand i's farthest reach (`far_m`, camera depth)."""
        centre_px, radius_px = reach_px
        if not np.all(np.isfinite(radius_px)):
            box = (-np.inf, -np.inf, np.inf, np.inf)
        else:
            lo = (centre_px - radius_px[:, None]).min(axis=0)
            hi = (centre_px + radius_px[:, None]).max(axis=0)
            box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        out = None
        for j, proj in enumerate(self._proj):
            p = proj.get(cam_id) if j != i else None
            if p is None or not p.overlaps(box) or p.min_depth_m >= far_m:
                continue
            r = p.raster()
            out = r if out is None else out.merged(r)
        return out

    def _project_compiled(self, i: int, res: TrackResult, cameras: dict[str, CameraModel]) -> None:
        """`_project`, one compiled call per camera (hands_kernel._project_loop): the hand's
        projection for the rasters, and its state row for the other hands' routing."""
        for state in self._state.values():
            state[i, -1] = 0.0  # not valid until projected below
        self._proj[i], self._ring_root[i] = {}, None
        if res.status == Status.LOST or not res.root2cam:
            return
        project = self._kernels[0]
        fingers = _f64(res.pose[6:])
        ring = np.empty((5, 3))
        proj = self._proj[i]
        for cid, T in res.root2cam.items():
            cam = cameras.get(cid)
            if cam is None:
                continue
            shape = (-(-cam.height_px // OCCLUDER_SCALE), -(-cam.width_px // OCCLUDER_SCALE))
            row = self._cam_state(cid)[i]
            q, z, ok, width, cells = out = hands_kernel.projection_buffers()
            project(fingers, *self._consts[i], _f64(T), camera_args(cam), OCCLUDER_SCALE, shape[0], shape[1],
                    ring, row, *out)
            a = row[15:20].tolist()  # box, nearest depth
            proj[cid] = HandProjection((a[0], a[1], a[2], a[3]), q, z, ok, width, shape, OCCLUDER_SCALE,
                                       cells=cells, min_depth_m=a[4])
        self._ring_root[i] = ring if proj else finger_points_root(res.pose[6:].reshape(5, 4),
                                                                  self.hands[i])[:, POINT_RING]

    def _project(self, i: int, res: TrackResult, cameras: dict[str, CameraModel]) -> None:
        if self._kernels is not None:
            self._project_compiled(i, res, cameras)
            return
        if res.status == Status.LOST or not res.root2cam:
            self._proj[i], self._rings[i], self._ring_root[i] = {}, {}, None
            return
        hand = self.hands[i]
        # forward kinematics once for all cameras: the occluder points (`hand_points_root`),
        # then the rings, projected in the same call
        chain = finger_points_root(res.pose[6:].reshape(5, 4), hand)  # (5, 5, 3)
        ring_root = self._ring_root[i] = chain[:, POINT_RING]
        pts = np.concatenate([palm_corners_root(hand), chain[:, :POINT_RING].reshape(20, 3), ring_root])
        self._proj[i], self._rings[i] = {}, {}
        for cid, T in res.root2cam.items():
            if cid not in cameras:
                continue
            p = self._proj[i][cid] = project_hand(hand, T, None, cameras[cid], points_root=pts)
            z = ring_root @ T[2, :3] + T[2, 3]
            self._rings[i][cid] = (p.extra_px, cameras[cid].fx / np.maximum(z, 1e-6))

    def step(self, t_ns: int, observations: dict[str, CameraObservation], cameras: dict[str, CameraModel],
             t_capture_ns_by_cam: dict[str, int] | None = None) -> list[TrackResult]:
        """Every hand on one frame set: one TrackResult per hand, in hand order. One hand: its
        tracker's own step, unchanged."""
        if len(self.hands) == 1:
            results = [self.trackers[0].step(t_ns, observations, cameras, t_capture_ns_by_cam)]
        else:
            results = []
            self._tip_rays.clear()  # shared within this frame set only
            for i, tracker in enumerate(self.trackers):
                obs_i = {cid: markers_of(o, self._marker_ids[i]) for cid, o in observations.items()}
                res = tracker.step(t_ns, obs_i, cameras, t_capture_ns_by_cam, route_tips=self._hooks[i])
                self._project(i, res, cameras)
                results.append(res)
        for i, res in enumerate(results):
            c = self.counters[i]
            c[res.status.value] += 1
            c["poses"] += 1
            self.last_status[i] = res.status
        return results


def _hand_constants(hand: HandModel) -> tuple[np.ndarray, ...]:
    """The compiled projection's hand arrays (writable, contiguous copies): base2root (5, 4, 4),
    link lengths (5, 3), ring offsets (5,), palm-box corners (8, 3), mean link radius (5,)."""
    arrays = (hand.base2root, hand.link_lengths_m, hand.ring_offsets_m, palm_corners_root(hand),
              hand.link_radii_m.mean(axis=1))
    return tuple(np.array(a, np.float64, order="C") for a in arrays)


__all__ = ["EXPLAINED_M", "EXPLAINED_RATIO", "MultiHandTracker", "OWN_FAR_M", "REACH_MARGIN_M", "check_hands",
           "explained_by_other", "hand_id_of", "markers_of",
           "projected_reach", "reach_spheres", "route_tips"]
