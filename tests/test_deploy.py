"""The secured rig of deploy/secure/ on loopback: TLS, mutual TLS and the router's access control.

Certificates come from deploy/secure/make-certs.sh (openssl, EC P-256) into a temporary
directory; the router runs the shipped deploy/secure/router.json5 and the clients the
shipped camera / fusion / recorder configs, with only file paths and the port replaced.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from common.messages import decode
from common.transport import find_free_tcp_port
from services.lifecycle import stop_processes
from services.router import ACL_DENIALS_LOG

REPO = Path(__file__).resolve().parents[1]
SECURE = REPO / "deploy" / "secure"
RIG = "default"  # the rig name deploy/secure/router.json5 is written for
P = f"handtrack/{RIG}"
SETTLE_S = 0.5  # declarations reach the router and come back

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")

# Zenoh counts denials nowhere; the router logs each one with --zenoh-log ACL_DENIALS_LOG.


def _make_certs(out: Path, *names: str, ca_cn: str = "handtrack test CA") -> Path:
    subprocess.run(["sh", str(SECURE / "make-certs.sh"), str(out), *names], check=True,
                   capture_output=True, env={**os.environ, "CA_CN": ca_cn})
    return out


def _config_text(name: str, certs: Path, port: int, cert: str | None = None) -> str:
    """A shipped deploy/secure config with the certificate paths and the endpoint replaced."""
    text = (SECURE / f"{name}.json5").read_text()
    if cert is not None:
        text = text.replace(f"/etc/handtrack/certs/{name}", f"{certs}/{cert}")
    text = text.replace("/etc/handtrack/certs/", f"{certs}/")
    return text.replace("ROUTER_HOST:7447", f"localhost:{port}").replace("tls/0.0.0.0:7447",
                                                                       f"tls/127.0.0.1:{port}")


def _write_config(tmp: Path, name: str, certs: Path, port: int, cert: str | None = None) -> Path:
    path = tmp / f"{name}-{cert or name}-{port}.json5"
    path.write_text(_config_text(name, certs, port, cert))
    return path


class Rig:
    """A running secured router and the means to open clients against it."""

    def __init__(self, tmp: Path, certs: Path, other_ca: Path):
        self.tmp, self.certs, self.other_ca = tmp, certs, other_ca
        self.port = find_free_tcp_port()
        self.log_path = tmp / "router.log"
        self._log = self.log_path.open("w")
        router_conf = _write_config(tmp, "router", certs, self.port)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.router", "--zenoh-config", str(router_conf), "--log-level",
             "WARNING", "--zenoh-log", ACL_DENIALS_LOG],
            cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT)

    def config(self, role: str, cert: str | None = None) -> zenoh.Config:
        return zenoh.Config.from_file(str(_write_config(self.tmp, role, self.certs, self.port, cert)))

    def open(self, role: str, cert: str | None = None) -> zenoh.Session:
        return zenoh.open(self.config(role, cert))

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with self.open("recorder"):
                    return
            except zenoh.ZError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    log = self.log_text()[-2000:]
                    raise AssertionError(f"the secured router did not start: {log}") from None
                time.sleep(0.1)

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def denials(self, what: str, key: str) -> int:
        """Access-control denials the router logged for `what` (e.g. "Put (ingress)") on `key`."""
        return self.log_text().count(f"is unauthorized to {what} on {key}\n")

    def close(self) -> None:
        stop_processes([self.proc], timeout_s=5.0)
        self._log.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    certs = _make_certs(tmp / "certs")
    other_ca = _make_certs(tmp / "other-ca", "cam0", "fusion", ca_cn="another CA")
    r = Rig(tmp, certs, other_ca)
    try:
        r.wait_ready()
        yield r
    finally:
        r.close()


class Inbox:
    """Samples received by a subscriber: (key, payload)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def counts(self) -> Counter:
        with self.lock:
            return Counter(self.items)


class Tokens:
    def __init__(self):
        self.lock = threading.Lock()
        self.keys: list[str] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with self.lock:
                self.keys.append(str(sample.key_expr))


def _set_tls(conf: zenoh.Config, **values: object) -> None:
    for name, value in values.items():
        value = str(value) if isinstance(value, Path) else value
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))


def _put_n(session: zenoh.Session, key: str, payload: bytes, n: int = 10) -> None:
    for _ in range(n):
        session.put(key, payload)
        time.sleep(0.01)


# --- authentication ------------------------------------------------------------------------------


def test_the_shipped_configs_parse():
    for path in sorted(SECURE.glob("*.json5")) + sorted((REPO / "deploy" / "zenoh").glob("*.json5")):
        zenoh.Config.from_file(str(path))


def test_a_client_with_a_certificate_of_the_rig_connects(rig):
    with rig.open("camera", "cam0") as s:
        assert len(s.info.routers_zid()) == 1


def test_a_client_without_a_certificate_is_refused(rig):
    conf = rig.config("camera", "cam0")
    _set_tls(conf, connect_certificate=None, connect_private_key=None, enable_mtls=False)
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_client_with_a_certificate_of_another_ca_is_refused(rig):
    conf = rig.config("camera", "cam0")
    other = rig.other_ca
    _set_tls(conf, connect_certificate=other / "cam0.pem", connect_private_key=other / "cam0-key.pem")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_plain_tcp_client_is_refused(rig):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{rig.port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_a_client_trusting_another_ca_refuses_the_router(rig):
    conf = rig.config("fusion")
    other = rig.other_ca
    _set_tls(conf, root_ca_certificate=other / "ca.pem", connect_certificate=other / "fusion.pem",
             connect_private_key=other / "fusion-key.pem")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


# --- access control ------------------------------------------------------------------------------


def test_permitted_flows_camera_to_fusion_and_recorder_fusion_to_recorder(rig):
    fusion_in, recorder_in, tokens = Inbox(), Inbox(), Tokens()
    with rig.open("fusion") as fusion, rig.open("recorder") as recorder, rig.open("camera", "cam0") as cam0:
        fusion.declare_subscriber(f"{P}/cam/*/features", fusion_in)
        fusion.liveliness().declare_subscriber(f"{P}/alive/cam/*", tokens, history=True)
        recorder.declare_subscriber(f"{P}/**", recorder_in)
        token = cam0.liveliness().declare_token(f"{P}/alive/cam/cam0")
        time.sleep(SETTLE_S)
        _put_n(cam0, f"{P}/cam/cam0/features", b"cam0-features")
        _put_n(cam0, f"{P}/cam/cam0/frame", b"cam0-frame")
        _put_n(fusion, f"{P}/fusion/pose", b"pose")
        _put_n(fusion, f"{P}/fusion/status", b"status")
        time.sleep(SETTLE_S)
        alive = {str(r.ok.key_expr) for r in fusion.liveliness().get(f"{P}/alive/cam/*", timeout=2.0)
                 if r.ok is not None}
        token.undeclare()
    assert fusion_in.counts()[(f"{P}/cam/cam0/features", b"cam0-features")] == 10
    got = recorder_in.counts()
    assert got[(f"{P}/cam/cam0/features", b"cam0-features")] == 10
    assert got[(f"{P}/cam/cam0/frame", b"cam0-frame")] == 10
    assert got[(f"{P}/fusion/pose", b"pose")] == 10
    assert got[(f"{P}/fusion/status", b"status")] == 10
    assert tokens.keys == [f"{P}/alive/cam/cam0"]
    assert alive == {f"{P}/alive/cam/cam0"}


def test_camera_cam0_cannot_publish_or_declare_liveliness_as_cam1(rig):
    fusion_in, recorder_in, tokens = Inbox(), Inbox(), Tokens()
    key1 = f"{P}/cam/cam1/info"
    before = rig.denials("Put (ingress)", key1)
    with rig.open("fusion") as fusion, rig.open("recorder") as recorder, rig.open("camera", "cam0") as cam0:
        fusion.declare_subscriber(f"{P}/cam/**", fusion_in)
        fusion.liveliness().declare_subscriber(f"{P}/alive/cam/*", tokens, history=True)
        recorder.declare_subscriber(f"{P}/**", recorder_in)
        time.sleep(SETTLE_S)
        forged_token = cam0.liveliness().declare_token(f"{P}/alive/cam/cam1")
        for _ in range(10):  # interleaved with permitted puts: the link itself works
            cam0.put(key1, b"forged")
            cam0.put(f"{P}/cam/cam0/info", b"own")
            time.sleep(0.01)
        time.sleep(SETTLE_S)
        alive = {str(r.ok.key_expr) for r in recorder.liveliness().get(f"{P}/alive/cam/*", timeout=2.0)
                 if r.ok is not None}
        forged_token.undeclare()
    for inbox in (fusion_in, recorder_in):
        got = inbox.counts()
        assert got[(f"{P}/cam/cam0/info", b"own")] == 10
        assert got[(key1, b"forged")] == 0, got
    assert tokens.keys == [] and alive == set()
    # Zenoh counts denials nowhere; its access-control log (TRACE) names each denied put.
    assert rig.denials("Put (ingress)", key1) - before >= 1, rig.log_text()[-2000:]


def test_recorder_may_only_subscribe_and_fusion_only_publish_poses_and_status(rig):
    watcher_in = Inbox()
    forged = {
        ("recorder", f"{P}/fusion/pose"), ("recorder", f"{P}/cam/cam0/features"),
        ("fusion", f"{P}/cam/cam0/features"), ("fusion", f"{P}/reference/pose"),
    }
    with rig.open("recorder") as watcher, rig.open("recorder") as recorder, rig.open("fusion") as fusion:
        watcher.declare_subscriber(f"{P}/**", watcher_in)
        time.sleep(SETTLE_S)
        sessions = {"recorder": recorder, "fusion": fusion}
        for _ in range(10):
            for who, key in sorted(forged):
                sessions[who].put(key, f"forged by {who}".encode())
            fusion.put(f"{P}/fusion/pose", b"pose")
            time.sleep(0.01)
        time.sleep(SETTLE_S)
    got = watcher_in.counts()
    assert got[(f"{P}/fusion/pose", b"pose")] == 10
    assert not [k for k in got if k[1].startswith(b"forged")], got


def test_a_camera_cannot_subscribe(rig):
    cam_in = Inbox()
    with rig.open("camera", "cam1") as cam1, rig.open("camera", "cam0") as cam0:
        cam1.declare_subscriber(f"{P}/**", cam_in)
        time.sleep(SETTLE_S)
        _put_n(cam0, f"{P}/cam/cam0/features", b"cam0-features")
        time.sleep(SETTLE_S)
    assert cam_in.counts() == Counter()


def test_secured_camera_agent_and_fusion_service_end_to_end(rig):
    """The real services on the shipped configs: cam0 is fused; an agent that claims to be cam1
    with cam0's certificate is never seen by fusion."""
    poses, poses_lock = [], threading.Lock()

    def on_pose(sample: zenoh.Sample) -> None:
        with poses_lock:
            poses.append(decode(sample.payload.to_bytes()))

    common = ["--rig-name", RIG, "--log-level", "WARNING"]
    cam_conf = str(_write_config(rig.tmp, "camera", rig.certs, rig.port, "cam0"))
    fusion_conf = str(_write_config(rig.tmp, "fusion", rig.certs, rig.port))
    procs = [subprocess.Popen([sys.executable, "-m", "services.fusion.service", "--mode", "type2",
                               "--deadline-ms", "60", "--zenoh-config", fusion_conf, *common],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)]
    try:
        with rig.open("recorder") as viewer:
            viewer.declare_subscriber(f"{P}/fusion/pose", on_pose)
            for cam in ("cam0", "cam1"):
                procs.append(subprocess.Popen(
                    [sys.executable, "-m", "services.camera_agent.agent", "--id", cam, "--source", "sim",
                     "--ideal", "--fps", "10", "--no-reference", "--zenoh-config", cam_conf, *common],
                    cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
            deadline = time.monotonic() + 12.0
            while time.monotonic() < deadline:
                with poses_lock:
                    if len(poses) >= 15:
                        break
                time.sleep(0.1)
    finally:
        codes = stop_processes(procs, timeout_s=5.0)
    with poses_lock:
        used = Counter(p.cameras_used for p in poses)
    assert sum(used.values()) >= 15, (used, procs[0].stderr.read()[-2000:])
    assert set(used) == {("cam0",)}, used
    assert all(c in (0, -15) for c in codes.values()), codes
