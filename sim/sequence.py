"""Rendered sequences of the simulated glove with their ground truth, shared by the detector
evaluation, the ring-classifier training, the calibration renders and the benches.

The dollied sequence: the simulated glove (`GloveMotion(hand, seed)`, frames every
`FRAME_STEP_NS`) seen by the sim rig's cameras, each camera DOLLIED along its optical axis so
that its distance to the workspace centre follows `eval_distance_m` between 0.3 and 0.7 m (a
cosine per camera, cameras out of phase). Moving the cameras rather than the hand keeps the
glove's own motion exactly the library motion, and lets both cameras see the hand close up in
turn. `blob_truth` labels detected blobs from the renderer's labels buffer.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.camera import CameraModel
from common.hand_model import N_FINGERS, HandModel, check_hands
from common.rig import Rig
from sim.motion import GloveMotion

FRAME_STEP_NS = 100_000_000  # 0.1 s between evaluated frames: a new posture every 15 frames
EVAL_DISTANCE_RANGE_M = (0.3, 0.7)
DOLLY_PERIOD_FRAMES = 50


def default_rig_path() -> Path:
    try:
        from common.rig import default_sim_rig_path
    except ImportError:  # older layout
        return Path(__file__).resolve().parents[2] / "deploy" / "rigs" / "sim-2cam.toml"
    return default_sim_rig_path()


def dolly_camera(cam: CameraModel, distance_m: float, target_world=(0.0, 0.0, 0.0)) -> CameraModel:
    """`cam` moved along its optical axis so the axis point nearest `target_world` is
    `distance_m` in front of it (same orientation and intrinsics)."""
    T = np.array(cam.cam2world, dtype=float)
    z = T[:3, 2]
    t = T[:3, 3]
    d0 = float(np.dot(np.asarray(target_world, float) - t, z))
    T[:3, 3] = t + z * (d0 - distance_m)
    return CameraModel(cam.cam_id, cam.width_px, cam.height_px, cam.K, cam.dist, T)


def eval_distance_m(frame: int, cam_index: int, distance_range_m=EVAL_DISTANCE_RANGE_M,
                    period_frames: int = DOLLY_PERIOD_FRAMES) -> float:
    """Camera-to-workspace distance of camera `cam_index` at frame `frame` (a cosine between
    the range ends, starting at the far end; camera k lags by k quarter periods)."""
    lo, hi = distance_range_m
    phase = 2 * math.pi * frame / period_frames + cam_index * math.pi / 2
    return 0.5 * (lo + hi) + 0.5 * (hi - lo) * math.cos(phase)


@dataclass
class EvalFrame:
    frame: int
    t_ns: int
    cam: CameraModel
    distance_m: float
    render: object  # RenderResult
    hand: HandModel | None = None  # the hand rendered (a randomised scene's scaled hand); hands[0]
    scene_seed: int | None = None  # the randomised scene's seed, None for the default scene
    hands: tuple[HandModel, ...] = ()  # render_hands_sequence: every hand rendered, in truth order
    poses_world: np.ndarray | None = None  # render_hands_sequence: (n_hands, 26) root2world poses


def render_sequence(hand: HandModel, seed: int, n_frames: int, rig: Rig,
                    distance_range_m=None, noise_sigma: float = 2.0,
                    t0_ns: int = 0, n_backgrounds: int | None = None,
                    scene: str = "default") -> Iterator[EvalFrame]:
    """The dollied sequence: for each frame, every rig camera (rig order).

    `scene="default"`: the glove `hand` with motion seed `seed`; backgrounds: the scene's one
    per camera (`Scene(seed)`), or with `n_backgrounds` a pool of that many seeded
    backgrounds used in turn (more clutter variety, for training); dolly range
    `distance_range_m` (default `EVAL_DISTANCE_RANGE_M`).
    `scene="randomised"`: the randomised scene `seed` (`sim.scene.draw_scene`): its scaled
    hand (`EvalFrame.hand`), motion, backgrounds, lighting and camera, dollied over the
    scene's `dolly_range_m` (unless `distance_range_m` is given) once over the n_frames; `noise_sigma` and
    `n_backgrounds` do not apply (the scene has its own sensor model)."""
    from sim import render as R

    if scene == "randomised":
        yield from _render_randomised(hand, seed, n_frames, rig, distance_range_m, t0_ns)
        return
    if scene != "default":
        raise ValueError(f"scene: expected 'default' or 'randomised', got {scene!r}")
    distance_range_m = EVAL_DISTANCE_RANGE_M if distance_range_m is None else distance_range_m
    motion = GloveMotion(hand, seed=seed)
    scene_ = R.Scene(seed=seed)
    appearance = R.GloveAppearance.from_hand(hand)
    pool: dict[int, np.ndarray] = {}
    n_cams = len(rig.cameras)
    for i in range(n_frames):
        t_ns = t0_ns + i * FRAME_STEP_NS
        pose = motion.pose(t_ns)
        for k, cam in enumerate(rig.cameras.values()):
            if n_backgrounds:
                j = (i * n_cams + k) % n_backgrounds
                if j not in pool:
                    pool[j] = R.make_background(cam.width_px, cam.height_px, [int(seed), 0xBA, j])
                background = pool[j]
            else:
                background = scene_.background(cam)
            d = eval_distance_m(i, k, distance_range_m)
            c = dolly_camera(cam, d)
            rng = np.random.default_rng([seed, i, k])
            res = R.render(pose, c, hand, background, appearance, rng=rng, noise_sigma=noise_sigma)
            yield EvalFrame(i, t_ns, c, d, res, hand)


TWO_HAND_DISTANCE_RANGE_M = (0.45, 0.8)  # two hands side by side need a wider view than one


def render_hands_sequence(hands, seed: int, n_frames: int, rig: Rig, motion: str = "independent",
                          distance_range_m=None, noise_sigma: float = 2.0, t0_ns: int = 0,
                          config=None, scene: str = "default") -> Iterator[EvalFrame]:
    """The dollied evaluation sequence with several gloves in one image.

    render_hands_sequence(hands, seed, n_frames, rig, motion="independent",
                          distance_range_m=None, noise_sigma=2.0, t0_ns=0, config=None,
                          scene="default")
        -> Iterator[EvalFrame], one per (frame, camera) in rig order, as `render_sequence`.

    hands: [right, left] HandModels in either order (one right and one left; e.g.
      `[load_default_hand("right"), load_default_hand("left")]`); their order is the truth's order.
      A single hand ([hand]) is the one-hand motion (`GloveMotion(hand, seed)`).
    motion: a `sim.motion.TWO_HAND_MOTIONS` kind ("independent", "clap", "crossing", "grasp")
      of `TwoHandMotion(right, left, seed, motion, config)` (`config`: a TwoHandConfig).
    distance_range_m: the dolly's range (default TWO_HAND_DISTANCE_RANGE_M, 0.45..0.8 m: both
      hands in view); backgrounds `Scene(seed)`, noise per (seed, frame, camera) as render_sequence.
    scene="randomised": the randomised scene `seed` (sim.scene) with every glove scaled to its
      hand length (`EvalFrame.hands` are those scaled hands), its look, lighting, occluder and
      camera model; the two-hand motion about the scene's motion centre, the same dolly range
      (not the scene's: it is for one hand); `noise_sigma` does not apply.

    Per frame: `EvalFrame.hands` (the HandModels), `EvalFrame.poses_world` (n_hands, 26),
    `EvalFrame.hand` = hands[0], and `EvalFrame.render` a RenderResult of `render_hands`: per
    hand `render.hands[k]` (HandRenderTruth: hand_id, side, pose_world, marker_ids,
    ring_centers_px (5, 2), ring_visible_px (5,) after occlusion by either hand,
    ring_centroid_px (5, 2)); labels of hand k = one-hand labels + k * HAND_LABEL_STRIDE
    (`sim.render.hand_labels(labels, k)` gives hand k's as one-hand labels, e.g. for blob_truth).
    """
    from sim import render as R
    from sim.motion import TwoHandMotion
    from sim.scene import RandomisedScene

    hands = tuple(hands)
    check_hands(hands)
    if scene not in ("default", "randomised"):
        raise ValueError(f"scene: expected 'default' or 'randomised', got {scene!r}")
    sc = None
    centre = (0.0, 0.0, 0.0)
    if scene == "randomised":
        sc = RandomisedScene(int(seed), hands[0])
        hands = (sc.hand,) + tuple(sc.scene_hand(h) for h in hands[1:])
        centre = sc.params.motion_config().centre_world_m
        if config is None:
            from sim.motion import TwoHandConfig

            config = TwoHandConfig(centre_world_m=centre)
    if len(hands) == 1:
        mo = GloveMotion(hands[0], seed=seed) if sc is None else sc.motion

        def poses_at(t_ns):
            return mo.pose(t_ns)[None]
    else:
        sides = [h.side for h in hands]
        if sorted(sides) != ["left", "right"]:
            raise ValueError(f"render_hands_sequence: expected a right and a left hand, got sides {sides}")
        r, l_ = sides.index("right"), sides.index("left")
        two = TwoHandMotion(hands[r], hands[l_], seed=seed, kind=motion, config=config)

        def poses_at(t_ns):
            p = two.poses(t_ns)
            return p[[0 if h.side == "right" else 1 for h in hands]]
    distance_range_m = TWO_HAND_DISTANCE_RANGE_M if distance_range_m is None else distance_range_m
    scene_ = R.Scene(seed=seed)
    appearances = [R.GloveAppearance.from_hand(h) for h in hands]
    for i in range(n_frames):
        t_ns = t0_ns + i * FRAME_STEP_NS
        poses = poses_at(t_ns)
        for k, cam in enumerate(rig.cameras.values()):
            d = eval_distance_m(i, k, distance_range_m)
            c = dolly_camera(cam, d, centre)
            if sc is not None:
                res = sc.render_hands(poses, c, hands, t_ns, np.random.default_rng([seed, i, k, 0x5C]))
            else:
                res = R.render_hands(poses, c, hands, scene_.background(cam), appearances,
                                     rng=np.random.default_rng([seed, i, k]), noise_sigma=noise_sigma)
            yield EvalFrame(i, t_ns, c, d, res, hands[0], sc.seed if sc is not None else None,
                            hands=hands, poses_world=poses.copy())


def _render_randomised(hand: HandModel, seed: int, n_frames: int, rig: Rig, distance_range_m,
                       t0_ns: int) -> Iterator[EvalFrame]:
    from sim.scene import RandomisedScene

    sc = RandomisedScene(int(seed), hand)
    dr = sc.params.dolly_range_m if distance_range_m is None else distance_range_m
    centre = sc.params.motion_config().centre_world_m
    period = max(n_frames, 2)  # one dolly period over the scene's frames
    for i in range(n_frames):
        t_ns = t0_ns + i * FRAME_STEP_NS
        pose = sc.motion.pose(t_ns)
        for k, cam in enumerate(rig.cameras.values()):
            d = eval_distance_m(i, k, dr, period)
            c = dolly_camera(cam, d, centre)
            res = sc.render(pose, c, t_ns, np.random.default_rng([seed, i, k, 0x5C]))
            yield EvalFrame(i, t_ns, c, d, res, sc.hand, sc.seed)


def render_scenes(hand: HandModel, seeds, frames_per_scene: int, rig: Rig,
                  scene: str = "randomised", **kwargs) -> Iterator[EvalFrame]:
    """`render_sequence` of each seed in `seeds` in turn (`frames_per_scene` frames each):
    the evaluation's and the trainers' way through many randomised scenes."""
    for s in seeds:
        yield from render_sequence(hand, int(s), frames_per_scene, rig, scene=scene, **kwargs)


def blob_truth(dbg, labels: np.ndarray) -> np.ndarray:
    """(n_blobs,) true class of each candidate blob of `dbg` (FeatureDebug): f when most of
    its pixels are labelled ring_label(f), else 5 (clutter). On a render_hands labels image
    only hand 0's rings count (blob_hand_truth tells every hand's apart)."""
    return blob_hand_truth(dbg, labels, n_hands=1)[0]


def blob_hand_truth(dbg, labels: np.ndarray, n_hands: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate blob of `dbg`: its true finger class (as blob_truth: f, or 5 = clutter)
    and the hand it belongs to (hand index k of render_hands, -1 for clutter): the ring label
    (of any of the first `n_hands` hands) most of its pixels carry, if more than half do."""
    from sim.render import HAND_LABEL_STRIDE, LABEL_RING_BASE

    clutter_class = N_FINGERS  # the ring classifier's clutter class follows the fingers

    n = len(dbg.blob_areas_px)
    out = np.full(n, clutter_class, np.int32)
    hand_of = np.full(n, -1, np.int32)
    if n == 0:
        return out, hand_of
    x0, y0, w, h = dbg.roi0_xywh_px
    lab = labels[y0:y0 + h, x0:x0 + w]
    bl = dbg.blob_labels_roi0
    ys, xs = np.nonzero(bl)
    b = bl[ys, xs] - 1
    v = lab[ys, xs].astype(np.int64)
    hand_k, part = v // HAND_LABEL_STRIDE, v % HAND_LABEL_STRIDE - LABEL_RING_BASE
    is_ring = (part >= 0) & (part < N_FINGERS) & (hand_k < n_hands) & (v > 0)
    n_cls = n_hands * N_FINGERS  # class index k * 5 + f; n_cls = other
    truth = np.where(is_ring, hand_k * N_FINGERS + part, n_cls)
    counts = np.zeros((n, n_cls + 1), np.int64)
    np.add.at(counts, (b, truth), 1)
    total = counts.sum(axis=1)
    best = np.argmax(counts[:, :n_cls], axis=1)
    major = counts[np.arange(n), best] * 2 > total
    out[major] = best[major] % N_FINGERS
    hand_of[major] = best[major] // N_FINGERS
    return out, hand_of
