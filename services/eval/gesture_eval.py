"""`handtrack-eval gesture`: the recogniser scored on labelled scripted sequences (sim/gestures.py).

The chain (default): every frame rendered for each rig camera, the camera agent's
FeatureExtractor, the features message codec, the fusion Tracker (type2), then the
Recogniser on its poses, in process (as fusion_eval does for fusion). `--truth-poses`: the
Recogniser on the scripted poses themselves (fast; for iteration).

Scores: per-kind precision and recall of the dynamic gestures (an event matches a label of
the same kind whose time range it overlaps; each label matches once), event latency (the
capture time of the pose that completed the event minus the label's true end, plus the
recogniser's own compute time), static-posture frame accuracy outside 100 ms around
transitions, and a user gesture (`check`) added from 5 demonstrations, scored on 20 new
instances. Templates come from training seeds' true poses; the scored scripts from test seeds.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from common.hand_model import HandModel
from services.gesture.recogniser import (
    GestureSet,
    Recogniser,
    RecogniserConfig,
    build_gesture_set,
    segments_of,
)
from sim.gestures import BUILTIN_KINDS, SEED_RANGES, USER_KINDS, GestureScript, frame_times_ns

FPS = 30.0
PARTS = ("dynamic", "static", "user")
TRAIN_SEED0 = SEED_RANGES["train"].start + 100
# The held-out figure's seeds (static +1, user +2), scored once after the thresholds were
# chosen on validation seeds (1007-1009). 2007-2009 and 2100 were scored before that and a
# threshold was tuned on them: they are no longer held out.
TEST_SEED0 = SEED_RANGES["test"].start + 200


def demos_from_scripts(hand: HandModel, scripts: list[GestureScript], config: RecogniserConfig,
                       fps: float = FPS) -> dict[str, list[np.ndarray]]:
    """Segment features per labelled kind: every segment the recogniser cuts from the scripts'
    true poses, given the label it overlaps most (segments overlapping none are left out)."""
    out: dict[str, list[np.ndarray]] = {}
    for sc in scripts:
        t = frame_times_ns(sc, fps)
        segs = segments_of(hand, t, sc.pose(t), config)
        labels = sc.labels
        for t0, t1, feats in segs:
            ov = [min(t1, b) - max(t0, a) for _, a, b in labels]
            k = int(np.argmax(ov))
            if ov[k] > 0:
                out.setdefault(labels[k][0], []).append(feats)
    return out


def train_builtin(hand: HandModel, config: RecogniserConfig, n_demos: int = 8,
                  seed0: int = TRAIN_SEED0, kinds: tuple[str, ...] = BUILTIN_KINDS) -> GestureSet:
    """The built-in gesture set: `n_demos` per kind from training-seed scripts."""
    scripts = [GestureScript(hand, seed0 + i, kinds, n_instances=len(kinds) + 1) for i in range(n_demos)]
    demos = demos_from_scripts(hand, scripts, config)
    source = f"sim/gestures.py training seeds {seed0}..{seed0 + n_demos - 1}"
    return build_gesture_set(demos, config, source=source)


def score_events(events, labels, kinds) -> dict:
    """Precision / recall per kind, and latencies of the matched events."""
    used = set()
    tp = {k: 0 for k in kinds}
    n_true = {k: 0 for k in kinds}
    n_pred = {k: 0 for k in kinds}
    latency_ms = []
    for e in events:
        n_pred[e.name] = n_pred.get(e.name, 0) + 1
    for kind, a, b in labels:
        n_true[kind] = n_true.get(kind, 0) + 1
        best, best_ov = None, 0
        for i, e in enumerate(events):
            if i in used or e.name != kind:
                continue
            ov = min(b, e.t_end_ns) - max(a, e.t_start_ns)
            if ov > best_ov:
                best, best_ov = i, ov
        if best is not None:
            used.add(best)
            tp[kind] = tp.get(kind, 0) + 1
            latency_ms.append((events[best].t_detect_ns - b) / 1e6)
    per_kind = {}
    for k in sorted(set(n_true) | set(n_pred)):
        p = tp.get(k, 0) / n_pred[k] if n_pred.get(k) else float("nan")
        r = tp.get(k, 0) / n_true[k] if n_true.get(k) else float("nan")
        per_kind[k] = {"precision": p, "recall": r, "true": n_true.get(k, 0), "events": n_pred.get(k, 0),
                       "matched": tp.get(k, 0)}
    total_tp = sum(tp.values())
    return {"per_kind": per_kind, "instances": sum(n_true.values()), "events": len(events),
            "precision": total_tp / max(len(events), 1), "recall": total_tp / max(sum(n_true.values()), 1),
            "latency_ms": latency_ms}


def run_recogniser(hand: HandModel, gestures: GestureSet | None, config: RecogniserConfig,
                   t_ns: np.ndarray, poses: np.ndarray, tracked: np.ndarray | None = None):
    rec = Recogniser(hand, gestures, config)
    events, postures, step_ms = [], [], []
    for k in range(len(t_ns)):
        t0 = time.thread_time_ns()  # CPU time: the machine may be shared
        state, ev = rec.step(int(t_ns[k]), poses[k], True if tracked is None else bool(tracked[k]))
        step_ms.append((time.thread_time_ns() - t0) / 1e6)
        for e in ev:
            e.t_detect_ns += int(step_ms[-1] * 1e6)  # the event leaves after its pose's processing
        events += ev
        postures.append(state.name)
    return events, np.array(postures, dtype=object), np.array(step_ms), rec.counters


class ChainPoses:
    """Rendered frames -> FeatureExtractor -> features codec -> Tracker (type2), per script."""

    def __init__(self, hand: HandModel, rig, prior, progress: bool = True):
        from common.obs_model import ObservationModel
        from services.camera_agent.features import FeatureExtractor
        from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
        from services.fusion.tracker import Mode, Tracker, TrackerConfig

        self.hand, self.rig, self.progress = hand, rig, progress
        self.extractor = FeatureExtractor(hand, RingClassifier.load(default_classifier_path()))
        self._tracker = lambda: Tracker(hand, ObservationModel(hand, prior=prior),
                                        TrackerConfig(mode=Mode.TYPE2, reference_cam=rig.reference_camera_id))
        self.frames = 0
        self.fusion_ms: list[float] = []

    def poses(self, script: GestureScript, t_ns: np.ndarray, seed: int, jobs: int = 1):
        """The chain's poses at `t_ns`; with `jobs` > 1 in that many forked processes, each on a
        run of the script cut at a rest (each with its own tracker, started on a still hand)."""
        if jobs <= 1 or len(t_ns) < 600:
            return self._poses(script, t_ns, seed)
        import multiprocessing as mp

        rests = np.array([s.t0_ns for s in script.segments
                          if s.kind == "rest" or s.kind.startswith("posture:")])
        cuts = [0]
        for q in range(1, jobs):
            target = t_ns[0] + (t_ns[-1] - t_ns[0]) * q // jobs
            r = rests[np.argmin(np.abs(rests - target))]
            cuts.append(int(np.searchsorted(t_ns, r)))
        cuts = sorted(set(cuts)) + [len(t_ns)]
        global _FORK_STATE
        _FORK_STATE = (self, script, t_ns, seed)
        with mp.get_context("fork").Pool(len(cuts) - 1) as pool:
            parts = pool.map(_chain_chunk, list(zip(cuts[:-1], cuts[1:], strict=True)))
        _FORK_STATE = None
        out = np.concatenate([p for p, _, _ in parts])
        tracked = np.concatenate([tr for _, tr, _ in parts])
        for _, _, ms in parts:
            self.fusion_ms += ms
        self.frames += len(t_ns)
        return out, tracked

    def _poses(self, script: GestureScript, t_ns: np.ndarray, seed: int, count: bool = True):
        from common.messages import decode
        from services.camera_agent.agent import observation_to_msg
        from services.fusion.service import observation_from_msg
        from services.fusion.tracker import Status
        from sim.source import SimSource

        sources = {}
        for cid, cam in self.rig.cameras.items():
            src = SimSource(cam, self.hand, seed=seed)
            src.motion = script  # the scripted gestures instead of the library motion
            sources[cid] = src
        tracker = self._tracker()
        out = np.zeros((len(t_ns), 26))
        tracked = np.zeros(len(t_ns), bool)
        it = range(len(t_ns))
        if self.progress:
            from tqdm import tqdm

            it = tqdm(it, desc=f"chain seed {seed}", unit="frame", leave=False)
        for k in it:
            obs = {}
            for cid, src in sources.items():
                cam = self.rig.cameras[cid]
                cap = src.capture(int(t_ns[k]))
                o, _ = self.extractor.extract(cap.image_bgr, cid, int(t_ns[k]))
                msg = decode(observation_to_msg(o, k, cam.width_px, cam.height_px, {}).encode())
                obs[cid] = observation_from_msg(msg)
            t0 = time.perf_counter()
            res = tracker.step(int(t_ns[k]), obs, dict(self.rig.cameras))
            self.fusion_ms.append((time.perf_counter() - t0) * 1e3)
            tracked[k] = res.status != Status.LOST
            if tracked[k]:
                out[k] = res.pose
        if count:
            self.frames += len(t_ns)
        return out, tracked


_FORK_STATE = None


def _chain_chunk(bounds):
    chain, script, t_ns, seed = _FORK_STATE
    a, b = bounds
    chain.progress = False
    chain.fusion_ms = []
    p, tr = chain._poses(script, t_ns[a:b], seed, count=False)
    return p, tr, chain.fusion_ms


def evaluate_gestures(hand: HandModel, n_instances: int = 208, n_posture_holds: int = 40,
                      truth_poses: bool = False, rig=None, prior=None, seed: int = TEST_SEED0,
                      config: RecogniserConfig | None = None, gestures: GestureSet | None = None,
                      n_user_demos: int = 5, n_user_test: int = 20, progress: bool = True,
                      parts: tuple[str, ...] = PARTS, pose_cache=None, jobs: int = 1,
                      cache_only: bool = False) -> dict:
    """`cache_only`: render and track the scripts into `pose_cache`, score nothing (so the
    test sequences can be rendered while thresholds are still being chosen on validation seeds)."""
    config = config or RecogniserConfig()
    t_start = time.perf_counter()
    if gestures is None:
        gestures = train_builtin(hand, config)
    chain = None if truth_poses else ChainPoses(hand, rig, prior, progress)

    cached = [0]

    def poses_of(script, s):
        t = frame_times_ns(script, FPS)
        if chain is None:
            return t, script.pose(t), None
        path = None
        if pose_cache is not None:  # the chain's poses of this exact script, from an earlier run
            from pathlib import Path

            path = Path(pose_cache) / f"chain-{script.mode}-{s}-{len(script.segments)}-{len(t)}.npz"
            if path.exists():
                z = np.load(path)
                if np.array_equal(z["t_ns"], t):
                    cached[0] += len(t)
                    return t, z["poses"], z["tracked"]
        p, tr = chain.poses(script, t, s, jobs)
        if path is not None:
            np.savez_compressed(path, t_ns=t, poses=p, tracked=tr)
        return t, p, tr

    report: dict = {"mode": "truth poses" if truth_poses else "chain (rendered, 2 cameras, type2)",
                    "config": asdict(config), "templates": {n: len(v) for n, v in gestures.templates.items()}}
    bars: dict[str, bool] = {}
    if cache_only:
        if pose_cache is None or chain is None:
            raise ValueError("cache_only needs pose_cache and the chain (not truth poses)")
        scripts = {"dynamic": lambda: _dynamic_script(hand, seed, n_instances),
                   "static": lambda: _static_script(hand, seed + 1, n_posture_holds),
                   "user": lambda: _user_script(hand, seed + 2, n_user_test)}
        for part in parts:
            sc = scripts[part]()
            poses_of(sc, sc.seed)
        report["chain"] = {"frames_tracked_here": chain.frames, "frames_from_cache": cached[0]}
        report["wall_s"] = time.perf_counter() - t_start
        report["bars"] = bars
        return report
    if "dynamic" in parts:
        report["dynamic"] = _dynamic(hand, gestures, config, seed, n_instances, poses_of)
        d = report["dynamic"]
        bars["dynamic_precision>=0.95"] = d["precision"] >= 0.95
        bars["dynamic_recall>=0.95"] = d["recall"] >= 0.95
        bars["instances>=200_kinds>=12"] = d["instances"] >= 200 and d["kinds"] >= 12
        bars["latency_p90<=150ms"] = d["latency_ms_p90"] <= 150
    if "static" in parts:
        report["static"] = _static(hand, config, seed + 1, n_posture_holds, poses_of)
        bars["static_accuracy>=0.97"] = report["static"]["frame_accuracy"] >= 0.97
    if "user" in parts:
        report["user_gesture"] = _user(hand, gestures, config, seed + 2, n_user_demos, n_user_test, poses_of)
        bars["user_recall>=0.9"] = report["user_gesture"]["recall"] >= 0.9
    if chain is not None:
        report["chain"] = {"frames_tracked_here": chain.frames, "frames_from_cache": cached[0]}
        if chain.fusion_ms:
            report["chain"].update(fusion_ms_p50=float(np.percentile(chain.fusion_ms, 50)),
                                   fusion_ms_p99=float(np.percentile(chain.fusion_ms, 99)))
    report["wall_s"] = time.perf_counter() - t_start
    report["bars"] = bars
    return report


DYNAMIC_REST_S = (0.4, 0.7)  # rests between the scored gestures (shorter than the default: render time)


def _dynamic_script(hand, seed, n_instances) -> GestureScript:
    return GestureScript(hand, seed, BUILTIN_KINDS, n_instances=n_instances, rest_s=DYNAMIC_REST_S)


def _static_script(hand, seed, n_posture_holds) -> GestureScript:
    return GestureScript(hand, seed, mode="postures", n_instances=n_posture_holds)


# the user gesture among the swipes that bring the hand back after a tick
USER_TEST_KINDS = (USER_KINDS[0], "swipe_left", "swipe_down")


def _user_script(hand, seed, n_user_test) -> GestureScript:
    return GestureScript(hand, seed, USER_TEST_KINDS, n_instances=n_user_test * len(USER_TEST_KINDS))


def _dynamic(hand, gestures, config, seed, n_instances, poses_of) -> dict:
    dyn = _dynamic_script(hand, seed, n_instances)
    t, p, tr = poses_of(dyn, seed)
    events, _, step_ms, counters = run_recogniser(hand, gestures, config, t, p, tr)
    dscore = score_events(events, dyn.labels, BUILTIN_KINDS)
    lat = np.array(dscore.pop("latency_ms"))
    compute_ms = float(np.percentile(step_ms, 99))
    dscore["latency_ms_p50"] = float(np.percentile(lat, 50)) if len(lat) else float("nan")
    dscore["latency_ms_p90"] = float(np.percentile(lat, 90)) if len(lat) else float("nan")
    dscore["kinds"] = len(BUILTIN_KINDS)
    dscore["frames"] = len(t)
    dscore["counters"] = dict(counters)
    dscore["recogniser_ms_p50"] = float(np.percentile(step_ms, 50))
    dscore["recogniser_ms_p99"] = compute_ms
    if tr is not None:
        dscore["tracked_share"] = float(np.mean(tr))
    return dscore


def _static(hand, config, seed, n_posture_holds, poses_of) -> dict:
    post = _static_script(hand, seed, n_posture_holds)
    t, p, tr = poses_of(post, seed)
    _, states, _, _ = run_recogniser(hand, None, config, t, p, tr)
    truth = post.posture_labels(t)
    scored = truth != ""
    acc = float(np.mean(states[scored] == truth[scored])) if scored.any() else float("nan")
    per_posture = {n: float(np.mean(states[truth == n] == n)) for n in sorted(set(truth[scored]))}
    confusion: dict[str, dict[str, int]] = {}
    for a, b in zip(truth[scored], states[scored], strict=True):
        if a != b:
            confusion.setdefault(a, {}).setdefault(b, 0)
            confusion[a][b] += 1
    return {"frame_accuracy": acc, "frames_scored": int(scored.sum()), "frames": len(t),
            "holds": n_posture_holds, "per_posture": per_posture, "errors": confusion}


def _user(hand, gestures, config, seed, n_user_demos, n_user_test, poses_of) -> dict:
    """A gesture the set does not have, added from `n_user_demos` demonstrations (training
    seeds), scored on `n_user_test` new instances mixed with swipes that share its directions."""
    user = USER_KINDS[0]
    demo_scripts = [GestureScript(hand, TRAIN_SEED0 + 500 + i, (user,), n_instances=1)
                    for i in range(n_user_demos)]
    demos = demos_from_scripts(hand, demo_scripts, config)
    gs = GestureSet(dict(gestures.templates), dict(gestures.thresholds), gestures.source, gestures.config)
    extra = build_gesture_set({user: demos.get(user, [])[:n_user_demos]}, config)
    gs.templates.update(extra.templates)
    gs.thresholds.update(extra.thresholds)
    kinds = USER_TEST_KINDS
    test = _user_script(hand, seed, n_user_test)
    test_labels = test.labels
    n_user = sum(1 for k, _, _ in test_labels if k == user)
    t, p, tr = poses_of(test, seed)
    events, _, _, _ = run_recogniser(hand, gs, config, t, p, tr)
    uscore = score_events(events, test_labels, kinds)
    uscore.pop("latency_ms")
    return {"name": user, "demos": len(demos.get(user, [])[:n_user_demos]),
            "instances": n_user, "recall": uscore["per_kind"][user]["recall"],
            "precision": uscore["per_kind"][user]["precision"], "all": uscore}


# --- the CLI subcommand (registered by services/eval/cli.py) ---------------------------------------


def add_parser(sub) -> None:
    """`handtrack-eval gesture`: self-contained, so other subcommands do not depend on it."""
    from pathlib import Path

    from services.cli import non_negative_int, positive_int

    g = sub.add_parser("gesture", help="gesture recognition on scripted simulated gestures",
                       description=__doc__.split("\n\n")[0] + " " + __doc__.split("\n\n")[1])
    g.add_argument("--truth-poses", action="store_true",
                   help="run the recogniser on the scripted poses (fast) instead of the whole chain")
    g.add_argument("--instances", type=positive_int, default=208,
                   help="dynamic gesture instances (208 = 16 of each of the 13 kinds)")
    g.add_argument("--holds", type=positive_int, default=40, help="static posture holds (40)")
    g.add_argument("--user-instances", type=positive_int, default=20,
                   help="new instances of the user gesture added from 5 demonstrations (20)")
    g.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to score (all)")
    g.add_argument("--seed", type=non_negative_int, default=TEST_SEED0,
                   help=f"test script seed ({TEST_SEED0}; static +1, user +2; templates from training "
                        f"seeds). Choose thresholds on validation seeds ({SEED_RANGES['validation'].start}.."
                        f"{SEED_RANGES['validation'].stop - 1}), never on test seeds")
    g.add_argument("--method", choices=["dtw", "euclidean"], default=RecogniserConfig().method,
                   help="segment matching: dynamic time warping or plain Euclidean on the resampled features")
    g.add_argument("--gestures", type=Path, default=None,
                   help="gesture set JSON (default: trained here from training-seed scripts)")
    g.add_argument("--pose-cache", type=Path, default=None,
                   help="keep the chain's poses of each script here (NPZ) and reuse them on the next run "
                        "(to re-score after changing the recogniser without rendering again)")
    g.add_argument("--jobs", type=positive_int, default=1,
                   help="render and track each long script in this many processes (1)")
    g.add_argument("--config", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a RecogniserConfig threshold (repeatable), e.g. on_flex_per_s=1.6: "
                        "for choosing thresholds on validation seeds")
    g.add_argument("--cache-only", action="store_true",
                   help="with --pose-cache: render and track the scripts into the cache, score nothing")
    g.add_argument("--json", type=Path, default=None, help="write the report as JSON here")
    g.add_argument("--quiet", action="store_true", help="no progress bars")
    g.set_defaults(func=_cmd_gesture)


def _config_overrides(items: list[str]) -> dict:
    from dataclasses import fields

    types = {f.name: type(getattr(RecogniserConfig(), f.name)) for f in fields(RecogniserConfig)}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in types or name == "method":
            raise ValueError(f"--config {item!r}: expected FIELD=VALUE with FIELD one of "
                             f"{', '.join(n for n in types if n != 'method')}")
        try:
            out[name] = types[name](value)
        except ValueError:
            raise ValueError(f"--config {item!r}: {value!r} is not a {types[name].__name__}") from None
    return out


def _cmd_gesture(args) -> int:
    import json
    import sys

    from common.hand_model import load_hand_model
    from common.obs_model import load_default_prior
    from common.rig import default_sim_rig_path, load_rig

    if args.json is not None and not args.json.parent.is_dir():
        raise ValueError(f"--json: directory {args.json.parent} does not exist")
    hand = load_hand_model()
    config = RecogniserConfig(method=args.method, **_config_overrides(args.config))
    gestures = GestureSet.load(args.gestures) if args.gestures else None
    rig = None if args.truth_poses else load_rig(default_sim_rig_path())
    prior = None if args.truth_poses else load_default_prior()
    report = evaluate_gestures(hand, n_instances=args.instances, n_posture_holds=args.holds,
                               truth_poses=args.truth_poses, rig=rig, prior=prior, seed=args.seed,
                               config=config, gestures=gestures, n_user_test=args.user_instances,
                               progress=not args.quiet, parts=tuple(args.parts), pose_cache=args.pose_cache,
                               jobs=args.jobs, cache_only=args.cache_only)
    if args.cache_only:
        c = report["chain"]
        print(f"cached the chain's poses in {args.pose_cache}: {c['frames_tracked_here']} frame sets "
              f"tracked, {c['frames_from_cache']} already there ({report['wall_s']:.0f} s)")
        return 0
    print(summary_text(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


def summary_text(report: dict) -> str:
    lines = [f"gesture evaluation: {report['mode']}"]
    d = report.get("dynamic")
    if d:
        lines.append(f"dynamic: {d['instances']} instances of {d['kinds']} kinds, {d['events']} events: "
                     f"precision {d['precision']:.3f} recall {d['recall']:.3f}; latency after the true end "
                     f"p50 {d['latency_ms_p50']:.0f} ms p90 {d['latency_ms_p90']:.0f} ms")
        for k, v in d["per_kind"].items():
            lines.append(f"  {k:12s} precision {v['precision']:.3f} recall {v['recall']:.3f} "
                         f"({v['matched']}/{v['true']}, {v['events']} events)")
    s = report.get("static")
    if s:
        lines.append(f"static: frame accuracy {s['frame_accuracy']:.4f} over {s['frames_scored']} frames "
                     f"(outside 100 ms of transitions); errors {s['errors']}")
    u = report.get("user_gesture")
    if u:
        lines.append(f"user gesture {u['name']!r} from {u['demos']} demonstrations: recall {u['recall']:.3f} "
                     f"precision {u['precision']:.3f} on {u['instances']} new instances")
    c = report.get("chain")
    if c:
        line = (f"chain: {c['frames_tracked_here']} frame sets tracked, "
                f"{c['frames_from_cache']} from --pose-cache")
        if "fusion_ms_p50" in c:
            line += f"; fusion p50 {c['fusion_ms_p50']:.1f} ms p99 {c['fusion_ms_p99']:.1f} ms (wall time)"
        lines.append(line)
    lines.append("bars: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in report["bars"].items()))
    lines.append(f"wall time {report['wall_s']:.0f} s")
    lines.append("")
    return "\n".join(lines)
