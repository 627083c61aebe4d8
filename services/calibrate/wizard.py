"""`handtrack-calibrate wizard`: from cameras and a glove to tracking, one step at a time.

Steps, in order, each with its check; everything lands in one folder (`--dir`):
  print       board.pdf, markers.pdf                       (print at 100 %, measure the bar)
  intrinsics  rig.toml, one camera at a time               (the quality gates of `intrinsics`)
  extrinsics  rig.toml with every camera's pose            (per-camera error, views, baselines)
  hand        hand.toml (T2 from root-marker frames; --hand-length-mm scales the hand)
  glove       glove_frames/, labels/ (proposals to review), glove_colour.json, ring_classifier.yml.gz
  track       a first type2 run: share of frame sets tracked (and, on the sim, the root error)
`setup.json` records the steps done; a rerun resumes at the first step not done (`--redo
STEP` repeats one). The wizard runs its own camera agents (calibration mode, then tracking
mode) on a private loopback Zenoh port, so nothing else on the network is involved.
`--sim` replaces the cameras by the simulator: rendered board views played by the agents for
the calibration steps, the simulated glove for the glove and tracking steps.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from common.rig import load_rig
from common.transport import find_free_tcp_port, loopback_config
from services.calibrate.board import BoardSpec, CalibrationError

STEPS = ("print", "intrinsics", "extrinsics", "hand", "glove", "track")
RIG_NAME = "setup"
MIN_TRACKED = 0.5  # share of frame sets a first run must track (type2 bars: see docs/real-rig.md)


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

    def _stop(self, procs: list[subprocess.Popen]) -> None:
        from services.lifecycle import stop_processes

        stop_processes(procs)

    def _calibrate(self, argv: list[str]) -> None:
        from services.calibrate import cli

        rc = cli.main(argv)
        if rc != 0:
            raise CalibrationError(f"step failed: handtrack-calibrate {' '.join(argv[:1])} (see above); "
                                   "fix it and run the wizard again to resume here")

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
                                 "--out", str(self.rig_path), *self._board_flags(), *self._zenoh_flags()])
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

    def _sim_world(self) -> None:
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
            self._sim_world()
        start = f"{time.time() + 2.0:.3f}"  # sim folders: played in step
        agents = [self._agent(c, sim[c], "--calibration", "--fps", "4", "--loop", "--start-at", start)
                  if c in sim else self._agent(c, s, "--calibration", "--rig", str(self.rig_path))
                  for c, s in self.cameras.items()]
        try:
            self._calibrate(["extrinsics", "--live", "--rig", str(self.rig_path), "--views",
                             str(self.args.views), "--out", str(self.rig_path), *self._board_flags(),
                             *self._zenoh_flags()])
        finally:
            self._stop(agents)
        rig = load_rig(self.rig_path)
        ref = rig.cameras[rig.reference_camera_id].cam2world
        base = [f"{c} {np.linalg.norm(m.cam2world[:3, 3] - ref[:3, 3]) * 1000:.0f} mm"
                for c, m in rig.cameras.items() if c != rig.reference_camera_id]
        self._done("extrinsics", "baselines " + ", ".join(base) + " (quality gates passed)")

    def _capture(self, cam_id: str, source: str, folder: Path, n: int, agent_flags: list[str]) -> None:
        from services.calibrate.live import capture_frames

        agent = self._agent(cam_id, source, *agent_flags)
        try:
            capture_frames(loopback_config(listen_port=self.port), RIG_NAME, cam_id, n, folder,
                           every_s=self.args.capture_every_s)
        finally:
            self._stop([agent])

    def step_hand(self) -> None:
        out = self.dir / "hand.toml"
        argv = ["hand", "--out", str(out), "--rig", str(self.rig_path)]
        if self.args.hand_length_mm:
            argv += ["--length-mm", f"{self.args.hand_length_mm:g}"]
        cam_id, source = next(iter(self.cameras.items()))
        if source == "sim":
            argv += ["--sim"]  # the simulator renders the root-marker fixture itself
        else:
            self._say("hand: put the glove on the T2 fixture (the root marker, docs/glove.md) in view of "
                      f"{cam_id}; the wizard captures {self.args.hand_frames} frames")
            self._confirm("Hand on the fixture.")
            folder = self.dir / "hand_frames"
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
        self._capture(cam_id, source, frames, self.args.glove_frames,
                      ["--calibration", "--rig", str(self.rig_path)])
        labels = self.dir / "labels"
        self._calibrate(["label", "--images", str(frames), "--out", str(labels)])
        self._confirm(f"Review {labels / 'review'}; fix {labels / 'labels.json'} and delete wrong masks.")
        gc, rc = self.dir / "glove_colour.json", self.dir / "ring_classifier.yml.gz"
        self._calibrate(["glove-colour", "--images", str(frames), "--masks", str(labels / "masks"),
                         "--skip-unmasked", "--out", str(gc)])
        self._calibrate(["glove", "--images", str(frames), "--labels", str(labels / "labels.json"),
                         "--out", str(rc), "--force", "--min-samples-per-class",
                         str(self.args.min_samples_per_class)])
        self._done("glove", f"{gc.name} and {rc.name} written")

    def step_track(self) -> None:
        from common import keys
        from common.messages import MessageError, decode
        from common.transport import open_session, sample_payload, subscribe_callback

        self._say(f"track: a first type2 run of {self.args.track_s:g} s; move the hand in the working volume")
        self._confirm("Hand in view of the cameras.")
        models = ["--rig", str(self.rig_path), "--hand", str(self.dir / "hand.toml"),
                  "--glove-colour", str(self.dir / "glove_colour.json"),
                  "--ring-classifier", str(self.dir / "ring_classifier.yml.gz")]
        poses, refs = [], {}

        def on_pose(sample):
            try:
                poses.append(decode(sample_payload(sample), "pose"))
            except MessageError:
                pass

        def on_ref(sample):
            try:
                m = decode(sample_payload(sample), "reference_pose")
                refs[m.t_capture_ns] = m
            except MessageError:
                pass

        # Fusion listens; the agents and this observer connect to it (peers do not forward).
        log = open(self.dir / "fusion.log", "a")  # noqa: SIM115
        procs = [subprocess.Popen([sys.executable, "-m", "services.fusion.service", "--mode", "type2",
                                   "--rig", str(self.rig_path), "--hand", str(self.dir / "hand.toml"),
                                   *self._common(), "--listen", f"tcp/127.0.0.1:{self.port}"],
                                  stdout=log, stderr=log)]
        time.sleep(1.0)  # its listener up before the others connect
        with open_session(loopback_config(connect_ports=[self.port])) as session:
            subs = [subscribe_callback(session, keys.fusion_pose(RIG_NAME), on_pose),
                    subscribe_callback(session, keys.reference_pose(RIG_NAME), on_ref)]
            procs += [self._agent(c, s, *models, *(["--fps", "10"] if s == "sim" else []))
                      for c, s in self.cameras.items()]
            try:
                time.sleep(self.args.track_s)
            finally:
                self._stop(procs)
                for s in subs:
                    s.undeclare()
        if not poses:
            raise CalibrationError("no pose from fusion-service (see fusion.log and agent-*.log in "
                                   f"{self.dir})")
        tracked = float(np.mean([p.status == "tracking" for p in poses]))
        check = f"{len(poses)} poses, {100 * tracked:.0f} % tracked"
        errs = [np.linalg.norm(p.root_position_m - _ref_root(refs[p.t_capture_ns]))
                for p in poses if p.t_capture_ns in refs and p.status == "tracking"]
        from common.hand_model import JOINT_DOF_NAMES

        joint = [np.abs(np.array([p.joints_rad[n] for n in JOINT_DOF_NAMES])
                        - np.asarray(refs[p.t_capture_ns].pose)[6:])
                 for p in poses if p.t_capture_ns in refs and p.status == "tracking"]
        joint_med = float(np.median(np.concatenate(joint))) if joint else None
        if errs:
            check += (f", root error median {np.median(errs) * 1000:.1f} mm, joint error median "
                      f"{joint_med:.3f} rad (sim truth)")
        self.state["track"] = {"poses": len(poses), "tracked": tracked,
                               "root_error_median_mm": float(np.median(errs) * 1000) if errs else None,
                               "joint_error_median_rad": joint_med}
        if tracked < MIN_TRACKED:
            raise CalibrationError(f"first run: {check}, under {100 * MIN_TRACKED:.0f} %: see "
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


def _ref_root(msg) -> np.ndarray:
    return np.asarray(msg.pose, float)[:3]  # the pose vector starts with the root translation (m)
