"""`handtrack-calibrate wizard`: from cameras and a glove to tracking, one step at a time.

Steps, in order, each with its check; everything lands in one folder (`--dir`):
  print       board.pdf, markers.pdf                       (print at 100 %, measure the bar)
  intrinsics  rig.toml, one camera at a time               (the quality gates of `intrinsics`)
  extrinsics  rig.toml with every camera's pose, extrinsic_views/ (per-camera error, views, baselines)
  hand        hand.toml (T2 from root-marker frames; --hand-length-mm scales the hand)
  glove       glove_frames/ (lossless), labels/ (to review), glove_colour.json, ring_classifier.yml.gz
  track       a first type2 run: continuity and tracking share (and, on the sim, the errors)
`setup.json` records the steps done; a rerun resumes at the first step not done (`--redo
STEP` repeats one). The wizard runs its own camera agents (calibration mode, then tracking
mode) on a private loopback Zenoh port, so nothing else on the network is involved.
`--sim` replaces the cameras by the simulator: rendered board views and T2-fixture frames
played by the agents for the calibration steps, the simulated glove for the glove and tracking
steps. The simulator renders from the shipped rig and hand (the truth); the calibrated files
go only to the solvers and to fusion, as on hardware, so their errors show in the figures.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common.rig import load_rig
from common.transport import find_free_tcp_port, loopback_config
from services.calibrate.board import BoardSpec, CalibrationError

STEPS = ("print", "intrinsics", "extrinsics", "hand", "glove", "track")
RIG_NAME = "setup"
MIN_CONTINUITY = 0.5  # share of frame sets a first run must not lose (a gross-failure gate; the type2 bar
# is 0.99 on the simulator: docs/real-rig.md)


class Wizard:
    def __init__(self, args):
        self.args = args
        self.dir: Path = args.dir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.state_path = self.dir / "setup.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else {"done": {}}
        self.cameras: dict[str, str] = dict(args.camera or [])
        if args.sim and not self.cameras:
            self.cameras = {"cam0": "sim", "cam1": "sim"}
        if not self.cameras:
            raise CalibrationError("give --camera ID=SOURCE for every camera (e.g. --camera cam0=/dev/video0 "
                                   "--camera cam1=/dev/video2), or --sim")
        self.spec = BoardSpec(args.board[0], args.board[1], args.square_mm / 1000, args.marker_mm / 1000,
                              args.dict)
        self.port = find_free_tcp_port()
        self.rig_path = self.dir / "rig.toml"

    # -- plumbing
    def _say(self, text: str) -> None:
        print(f"\n== {text}", flush=True)

    def _confirm(self, prompt: str) -> None:
        if self.args.yes:
            print(f"   {prompt} [--yes]")
            return
        input(f"   {prompt} Press Enter when ready. ")

    def _common(self) -> list[str]:
        return ["--rig-name", RIG_NAME, "--no-multicast-scouting"]

    def _zenoh_flags(self) -> list[str]:
        return [*self._common(), "--listen", f"tcp/127.0.0.1:{self.port}"]

    def _agent(self, cam_id: str, source: str, *extra: str) -> subprocess.Popen:
        log = open(self.dir / f"agent-{cam_id}.log", "a")  # noqa: SIM115 (the process owns it)
        return subprocess.Popen([sys.executable, "-m", "services.camera_agent.agent", "--id", cam_id,
                                 "--source", source, *self._common(), "--connect",
                                 f"tcp/127.0.0.1:{self.port}", *extra], stdout=log, stderr=log)

    def _sim_world(self) -> Path:
        """--sim: the rig the simulator renders (the truth); the calibrated rig.toml only ever
        goes to the solvers and to fusion, as on hardware."""
        from common.rig import default_sim_rig_path

        return default_sim_rig_path()

    def _stop(self, procs: list[subprocess.Popen]) -> None:
        from services.lifecycle import stop_processes

        stop_processes(procs)

    def _calibrate(self, argv: list[str]) -> None:
        from services.calibrate import cli

        rc = cli.main(argv)
        if rc != 0:
            raise CalibrationError(f"step failed: handtrack-calibrate {' '.join(argv[:1])} (see above); "
                                   "fix it and run the wizard again to resume here")

    def _live_waits(self, collect_s: float) -> list[str]:
        """The agent was just started: its first frame may take up to --startup-timeout-s."""
        start_s = self.args.startup_timeout_s
        return ["--no-frames-s", f"{start_s:g}", "--timeout-s", f"{start_s + collect_s:g}"]

    def _board_flags(self) -> list[str]:
        s = self.spec
        return ["--board", f"{s.squares_x}x{s.squares_y}", "--square-mm", f"{s.square_m * 1000:g}",
                "--marker-mm", f"{s.marker_m * 1000:g}", "--dict", s.dictionary]

    def _done(self, step: str, check: str) -> None:
        self.state["done"][step] = {"check": check, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.state_path.write_text(json.dumps(self.state, indent=1))
        print(f"   check: {check}")

    # -- the steps
    def step_print(self) -> None:
        for target in ("board", "markers"):
            argv = ["print", target, "--out", str(self.dir / f"{target}.pdf"), "--paper", self.args.paper]
            self._calibrate(argv + self._board_flags() if target == "board" else argv)
        self._confirm("Print board.pdf and markers.pdf at 100 % (actual size); the scale bar must measure "
                      "100 mm. Glue the board flat; attach the markers to the glove (docs/glove.md).")
        self._done("print", "board.pdf and markers.pdf written; scale bar to be measured on the print")

    def _sim_board_source(self, cam_id: str) -> str:
        """--sim: rendered board views of this camera, for its calibration agent to play."""
        from common.rig import default_sim_rig_path
        from services.calibrate.board import random_intrinsics_views, render_board
        from sim.render import make_background

        cam = load_rig(default_sim_rig_path()).cameras[cam_id]
        folder = self.dir / "sim" / f"intrinsics-{cam_id}"
        if not folder.exists():
            folder.mkdir(parents=True)
            bg = make_background(cam.width_px, cam.height_px, [3, 7])
            rng = np.random.default_rng(3)
            for i, v in enumerate(random_intrinsics_views(self.spec, cam, self.args.views + 6, seed=3,
                                                          min_visible=0.5)):
                cv2.imwrite(str(folder / f"view{i:03d}.png"),
                            render_board(self.spec, cam, v, background=bg, rng=rng).image_bgr)
        return str(folder)

    def step_intrinsics(self) -> None:
        checks = []
        for cam_id, source in self.cameras.items():
            self._say(f"intrinsics of {cam_id}: move the board slowly through the whole image, tilted "
                      "30-45 deg in every direction, close enough to fill a third of the image")
            src = self._sim_board_source(cam_id) if source == "sim" else source
            extra = ["--fps", "10", "--loop"] if source == "sim" else []
            self._confirm(f"Hold the board in front of {cam_id}.")
            agent = self._agent(cam_id, src, "--calibration", *extra)
            try:
                self._calibrate(["intrinsics", "--live", "--id", cam_id, "--views", str(self.args.views),
                                 "--out", str(self.rig_path), *self._live_waits(120.0), *self._board_flags(),
                                 *self._zenoh_flags()])
            finally:
                self._stop([agent])
            c = load_rig(self.rig_path).cameras[cam_id]
            checks.append(f"{cam_id} fx {c.fx:.1f} fy {c.fy:.1f} px")
        self._done("intrinsics", "; ".join(checks) + " (quality gates passed)")

    def _sim_extrinsic_sources(self) -> dict[str, str]:
        from common.rig import default_sim_rig_path
        from services.calibrate.sim import extrinsic_board_poses, render_extrinsic_views

        truth = load_rig(default_sim_rig_path())
        root = self.dir / "sim" / "extrinsics"
        if not root.exists():
            views = render_extrinsic_views(truth, self.spec, extrinsic_board_poses(truth, self.spec,
                                                                                 self.args.views + 4, seed=4),
                                           seed=4, progress=False)
            for cid, ims in views.items():
                (root / cid).mkdir(parents=True)
                for i, im in enumerate(ims):
                    cv2.imwrite(str(root / cid / f"view{i:03d}.png"), im)
        return {c: str(root / c) for c in self.cameras}

    def _sim_reference_pose(self) -> None:
        from common.camera import CameraModel
        from common.rig import Rig, default_sim_rig_path, rig_to_toml

        truth = load_rig(default_sim_rig_path())
        rig = load_rig(self.rig_path)
        ref = rig.reference_camera_id
        cams = {c: CameraModel(c, m.width_px, m.height_px, m.K, m.dist,
                               truth.cameras[c].cam2world if c == ref else m.cam2world)
                for c, m in rig.cameras.items()}
        self.rig_path.write_text(rig_to_toml(Rig(rig.name, cams)))

    def step_extrinsics(self) -> None:
        self._say("extrinsics: hold the board still where two cameras see it, then move it; repeat all round")
        self._confirm("Start with the board in view of two cameras.")
        sim = self._sim_extrinsic_sources() if "sim" in self.cameras.values() else {}
        if sim:  # the world of the simulated glove: the reference camera keeps its sim pose
            self._sim_reference_pose()
        start = f"{time.time() + 2.0:.3f}"  # sim folders: played in step
        agents = [self._agent(c, sim[c], "--calibration", "--fps", "4", "--loop", "--start-at", start)
                  if c in sim else self._agent(c, s, "--calibration", "--rig", str(self.rig_path))
                  for c, s in self.cameras.items()]
        try:
            self._calibrate(["extrinsics", "--live", "--rig", str(self.rig_path), "--views",
                             str(self.args.views), "--out", str(self.rig_path), "--save-images",
                             str(self.dir / "extrinsic_views"), *self._live_waits(180.0),
                             *self._board_flags(), *self._zenoh_flags()])
        finally:
            self._stop(agents)
        rig = load_rig(self.rig_path)
        ref = rig.cameras[rig.reference_camera_id].cam2world
        base = [f"{c} {np.linalg.norm(m.cam2world[:3, 3] - ref[:3, 3]) * 1000:.0f} mm"
                for c, m in rig.cameras.items() if c != rig.reference_camera_id]
        self._done("extrinsics", "baselines " + ", ".join(base) + " (quality gates passed)")

    def _capture(self, cam_id: str, source: str, folder: Path, n: int, agent_flags: list[str],
                 every_s: float | None = None) -> None:
        from services.calibrate.live import capture_frames

        agent = self._agent(cam_id, source, *agent_flags)
        try:
            start_s = self.args.startup_timeout_s
            capture_frames(loopback_config(listen_port=self.port), RIG_NAME, cam_id, n, folder,
                           every_s=self.args.capture_every_s if every_s is None else every_s,
                           no_frames_s=start_s, timeout_s=start_s + 120.0)
        finally:
            self._stop([agent])

    def _sim_hand_source(self, cam_id: str) -> str:
        """--sim: frames of the T2 fixture (palm marker and root marker) seen by the true camera,
        with the shipped hand's T2, for a calibration agent to play."""
        from common.hand_model import load_hand_model
        from services.calibrate.hand import DEFAULT_ROOT_MARKER_ID, simulate_t2_frames

        folder = self.dir / "sim" / f"hand-{cam_id}"
        if not folder.exists():
            folder.mkdir(parents=True)
            cam = load_rig(self._sim_world()).cameras[cam_id]
            rm2root = np.eye(4)
            rm2root[:3, 3] = np.asarray(self.args.root_offset_mm) / 1000.0
            frames = simulate_t2_frames(load_hand_model(), cam, 0, DEFAULT_ROOT_MARKER_ID, 0.030, rm2root,
                                        self.args.hand_frames, seed=0)
            for i, im in enumerate(frames):
                cv2.imwrite(str(folder / f"view{i:03d}.png"), im)
        return str(folder)

    def step_hand(self) -> None:
        out = self.dir / "hand.toml"
        argv = ["hand", "--out", str(out), "--rig", str(self.rig_path), "--root-offset-mm",
                *(f"{x:g}" for x in self.args.root_offset_mm)]
        if self.args.hand_length_mm:
            argv += ["--length-mm", f"{self.args.hand_length_mm:g}"]
        cam_id, source = next(iter(self.cameras.items()))
        self._say("hand: put the glove on the T2 fixture (the root marker, docs/glove.md) in view of "
                  f"{cam_id}; the wizard captures {self.args.hand_frames} frames")
        self._confirm("Hand on the fixture.")
        folder = self.dir / "hand_frames"
        if source == "sim":  # the fixture's frames played by a camera agent, captured as from a camera
            self._capture(cam_id, self._sim_hand_source(cam_id), folder, self.args.hand_frames,
                          ["--calibration", "--rig", str(self.rig_path), "--fps", "10", "--loop"],
                          every_s=0.1)
        else:
            self._capture(cam_id, source, folder, self.args.hand_frames,
                          ["--calibration", "--rig", str(self.rig_path)])
        argv += ["--images", str(folder), "--cam", cam_id]
        self._calibrate(argv)
        self._done("hand", f"{out.name} written")

    def step_glove(self) -> None:
        cam_id, source = next(iter(self.cameras.items()))
        frames = self.dir / "glove_frames"
        self._say(f"glove: move the gloved hand in view of {cam_id} (palm marker visible, fingers spread and "
                  f"bending); the wizard captures {self.args.glove_frames} frames")
        self._confirm("Glove in view.")
        world = self._sim_world() if source == "sim" else self.rig_path  # sim: rendered by the true camera
        # lossless frames: the pixels the agent's features see (a JPEG's chroma subsampling shifts the
        # small rings' colours: on the sim 80 % of the proposals right instead of 96 %)
        self._capture(cam_id, source, frames, self.args.glove_frames,
                      ["--calibration", "--rig", str(world), "--frame-encoding", "png"])
        labels = self.dir / "labels"
        gc, rc = self.dir / "glove_colour.json", self.dir / "ring_classifier.yml.gz"
        self._calibrate(["label", "--images", str(frames), "--out", str(labels)])
        self._confirm(f"Review {labels / 'review'}; delete wrong masks in {labels / 'masks'}.")
        self._calibrate(["glove-colour", "--images", str(frames), "--masks", str(labels / "masks"),
                         "--skip-unmasked", "--out", str(gc)])
        # the rings again, found with this glove's colour as the agents will find them
        self._calibrate(["label", "--images", str(frames), "--out", str(labels), "--glove-colour", str(gc)])
        self._confirm(f"Review {labels / 'review'}; fix {labels / 'labels.json'}.")
        rc.unlink(missing_ok=True)
        self._calibrate(["glove", "--images", str(frames), "--labels", str(labels / "labels.json"),
                         "--glove-colour", str(gc), "--out", str(rc), "--force", "--min-samples-per-class",
                         str(self.args.min_samples_per_class)])
        self._done("glove", f"{gc.name} and {rc.name} written")

    def step_track(self) -> None:
        self._say(f"track: a first type2 run of {self.args.track_s:g} s; move the hand in the working volume")
        self._confirm("Hand in view of the cameras.")
        models = ["--glove-colour", str(self.dir / "glove_colour.json"),
                  "--ring-classifier", str(self.dir / "ring_classifier.yml.gz")]
        fps = self.args.track_fps or 30.0
        n_poses = max(int(round(self.args.track_s * fps)), 4)
        agents = {}
        for c, s in self.cameras.items():
            # --sim: the true rig and glove render, ahead (the renderer's cost stays out of the run);
            # P frames play forwards then backwards, and a run of 2 P - 2 frame sets sees each
            # twice whichever frame the wall clock starts at.
            if s == "sim":
                agents[c] = (s, ["--rig", str(self._sim_world()), *models, "--fps", f"{fps:g}",
                                 "--prerender-frames", str(n_poses // 2 + 1)])
            else:
                agents[c] = (s, ["--rig", str(self.rig_path), "--hand", str(self.dir / "hand.toml"), *models])
        run = track_run(self.dir, self.port, agents, ["--rig", str(self.rig_path), "--hand",
                                                      str(self.dir / "hand.toml")], n_poses,
                        self.args.startup_timeout_s)
        fig = run.figures(n_poses, fps) | {"fps": fps}
        check = (f"{fig['poses']} poses from the first tracked one ({fig['warmup_poses']} before it) at "
                 f"{fps:g} fps, {100 * (fig['frame_sets_share'] or 0):.0f} % of the frame slots, "
                 f"{100 * fig['both_cameras_share']:.0f} % with both cameras, "
                 f"continuity {fig['continuity']:.3f}, {100 * fig['tracking_share']:.0f} % tracked")
        if fig["root_pos_median_mm"] is not None:
            check += (f", root error median {fig['root_pos_median_mm']:.1f} mm / "
                      f"{fig['root_rot_median_deg']:.2f} deg, finger joint error median "
                      f"{fig['finger_dof_median_abs_rad']:.3f} rad, worst-DOF RMSE "
                      f"{fig['finger_dof_rmse_rad']:.3f} rad (sim truth)")
        # ("tracked" and "root_error_median_mm": the names of earlier setup.json files)
        self.state["track"] = fig | {"tracked": fig["tracking_share"],
                                     "root_error_median_mm": fig["root_pos_median_mm"]}
        self.state_path.write_text(json.dumps(self.state, indent=1))
        if fig["continuity"] < MIN_CONTINUITY:
            raise CalibrationError(f"first run: {check}; continuity under {MIN_CONTINUITY:g}: see "
                                   "docs/real-rig.md 'When tracking is poor'")
        self._done("track", check)

    def run(self) -> int:
        redo = set(self.args.redo or [])
        for step in STEPS:
            if step in self.state["done"] and step not in redo:
                print(f"== {step}: done ({self.state['done'][step]['check']})")
            else:
                self._say(f"step {STEPS.index(step) + 1} of {len(STEPS)}: {step}")
                self.port = find_free_tcp_port()  # a fresh private port per step
                getattr(self, f"step_{step}")()
            if self.args.until == step:  # also when the step was already done
                break
        files = [n for n in ("rig.toml", "hand.toml", "glove_colour.json", "ring_classifier.yml.gz")
                 if (self.dir / n).exists()]
        print(f"\nrig files in {self.dir}: {', '.join(files) or 'none yet'}")
        return 0


@dataclass
class TrackRun:
    """What a tracking run received: fusion's poses from its first one on, and the truths."""

    poses: list = field(default_factory=list)  # PoseMsg, in arrival order
    refs: dict = field(default_factory=dict)  # t_capture_ns -> (26,) true pose (sim only)

    @property
    def warmup(self) -> int:
        """Poses before the first tracked one (the hand not found yet; all of them if never)."""
        return next((i for i, p in enumerate(self.poses) if p.status == "tracking"), len(self.poses))

    def figures(self, n_poses: int | None = None, fps: float | None = None) -> dict:
        """Continuity (share of frame sets with a tracked or predicted hand) and tracking share,
        as `handtrack-eval fusion` defines them, over `n_poses` poses from the first tracked
        one (the evaluation's sequence starts on the open hand in view, so its first frame
        tracks; here the warm-up before it is counted apart); on the simulator the errors
        against the truth on the tracked poses (common.metrics). With `fps`, `frame_sets_share`:
        poses over the camera's frame slots their capture times span (under 1: the agents or
        fusion fell behind and frames were skipped)."""
        from common.hand_model import load_hand_model
        from common.metrics import finger_dof_errors, root_errors

        w = self.warmup
        window = self.poses[w:] if n_poses is None else self.poses[w:w + n_poses]
        status = [p.status for p in window]
        out = {"poses": len(status), "warmup_poses": w,
               "continuity": float(np.mean([s != "lost" for s in status])) if status else 0.0,
               "tracking_share": float(np.mean([s == "tracking" for s in status])) if status else 0.0,
               "both_cameras_share": (float(np.mean([len(p.cameras_used) >= 2 for p in window]))
                                      if status else 0.0),
               "root_pos_median_mm": None, "root_rot_median_deg": None, "finger_dof_median_abs_rad": None,
               "finger_dof_rmse_rad": None, "poses_with_truth": 0, "frame_sets_share": None}
        if fps and len(window) >= 2:
            span_ns = window[-1].t_capture_ns - window[0].t_capture_ns
            out["frame_sets_share"] = len(window) / (round(span_ns * fps / 1e9) + 1)
        pairs = [(p.to_pose_vector(), self.refs[p.t_capture_ns]) for p in window
                 if p.status == "tracking" and p.t_capture_ns in self.refs]
        if pairs:
            est, ref = (np.array(x) for x in zip(*pairs, strict=True))
            f = finger_dof_errors(est, ref, load_hand_model())
            out |= {k: v for k, v in root_errors(est, ref).items() if k in out}
            out["finger_dof_median_abs_rad"] = f["finger_dof_median_abs_rad"]
            out["finger_dof_rmse_rad"] = f["finger_dof_rmse_rad"]
            out["poses_with_truth"] = len(pairs)
        return out


def track_run(log_dir: Path, port: int, agents: dict[str, tuple[str, list[str]]], fusion_flags: list[str],
              n_poses: int, startup_timeout_s: float = 120.0) -> TrackRun:
    """A type2 run: a Zenoh router here on `port`, the camera agents (cam_id -> (source, flags))
    and fusion-service its clients. Fusion starts once every agent publishes features, so its
    first frame sets hold every camera (started first, it tracked the first frames from the
    camera whose agent came up first: 0.5-0.9 rad finger errors in the first 8 poses of a run on
    the simulator); the run ends `n_poses` poses after fusion's first tracked one (however long
    this machine takes to start them; `startup_timeout_s` bounds each wait)."""
    import threading

    import zenoh

    from common import keys
    from common.messages import MessageError, decode
    from common.transport import open_session, sample_payload, subscribe_callback
    from services.lifecycle import stop_processes

    run = TrackRun()
    lock = threading.Lock()
    status_seen, first_pose, tracked, enough, cameras_up = (threading.Event() for _ in range(5))
    publishing: set[str] = set()

    def on_features(sample) -> None:  # the key alone: which agents publish
        if cameras_up.is_set():
            return
        try:
            cam_id = keys.parse_key(str(sample.key_expr)).cam_id
        except ValueError:
            return
        with lock:
            publishing.add(cam_id)
            if publishing >= set(agents):
                cameras_up.set()

    def on_sample(sample) -> None:
        try:
            msg = decode(sample_payload(sample))
        except MessageError:
            return
        key = str(sample.key_expr)
        with lock:
            if key.endswith("/fusion/status"):
                status_seen.set()
            elif key.endswith("/fusion/pose") and not enough.is_set():
                run.poses.append(msg)
                first_pose.set()
                if msg.status == "tracking":
                    tracked.set()
                if tracked.is_set() and len(run.poses) - run.warmup >= n_poses:
                    enough.set()
            elif key.endswith("/reference/pose"):
                run.refs[msg.t_capture_ns] = np.asarray(msg.pose, float)

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    zargs = ["--rig-name", RIG_NAME, "--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
             "--no-multicast-scouting"]
    procs: dict[str, subprocess.Popen] = {}

    def spawn(name: str, argv: list[str]) -> None:
        log = open(log_dir / f"{name}.log", "a")  # noqa: SIM115 (the process owns it)
        procs[name] = subprocess.Popen([sys.executable, "-m", *argv, *zargs], stdout=log, stderr=log)

    def wait(event: threading.Event, what: str) -> None:
        deadline = time.monotonic() + startup_timeout_s
        while not event.wait(0.2):
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                raise CalibrationError(f"{dead[0]} exited (code {procs[dead[0]].returncode}) while {what}; "
                                       f"see {log_dir / (dead[0] + '.log')}")
            if time.monotonic() > deadline:
                raise CalibrationError(f"no {what} within {startup_timeout_s:g} s (a busy machine? raise "
                                       f"--startup-timeout-s); see fusion.log and agent-*.log in {log_dir}")

    with open_session(conf) as router:
        subs = [subscribe_callback(router, k, on_sample) for k in
                (keys.fusion_status(RIG_NAME), keys.fusion_pose(RIG_NAME), keys.reference_pose(RIG_NAME))]
        subs.append(subscribe_callback(router, keys.cams_all(RIG_NAME, "features"), on_features))
        try:
            for cam_id, (source, flags) in agents.items():
                spawn(f"agent-{cam_id}", ["services.camera_agent.agent", "--id", cam_id, "--source", source,
                                          *flags])
            wait(cameras_up, "features from every camera (camera agents starting)")
            spawn("fusion", ["services.fusion.service", "--mode", "type2", *fusion_flags])
            wait(status_seen, "fusion status (fusion-service starting)")
            wait(first_pose, "first pose")
            wait(tracked, "tracked pose (the palm marker not found by any camera?)")
            wait(enough, f"{n_poses} poses")
        finally:
            stop_processes(list(procs.values()))
            for sub in subs:
                sub.undeclare()
    return run
