"""A live source that stops delivering (an unplugged camera): the agent withdraws its
liveliness token, retries, and restores the token when frames come back."""

from __future__ import annotations

import threading
import time

from common import keys
from common.hand_model import load_hand_model
from common.rig import default_sim_rig_path, load_rig
from common.transport import find_free_tcp_port, loopback_config, open_session, subscribe_alive
from services.camera_agent.agent import AgentConfig, CameraAgent
from services.camera_agent.sources import SourceLost
from sim.source import SimSource


class FlakySource:
    """The ideal sim source, with the device unplugged after a few frames (stands in for V4L2)."""

    kind = "device"

    def __init__(self, inner: SimSource, frames_before_loss: int):
        self.inner, self.left, self.lost_once = inner, frames_before_loss, False

    def close(self) -> None:
        pass

    def frames(self):
        for capture in self.inner.frames():
            if not self.lost_once and self.left == 0:
                self.lost_once = True
                raise SourceLost("video device test0 stopped delivering frames")
            self.left -= 1
            yield capture


def test_lost_source_withdraws_liveliness_and_recovers():
    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    cam = rig.cameras["cam0"]
    source = FlakySource(SimSource(cam, hand, fps=20, ideal=True, duration_s=6.0), frames_before_loss=10)
    config = AgentConfig(cam_id="cam0", source="device", rig_name="lost", rig=rig, hand=hand, fps=20,
                         ideal=True, retry_s=1.0)
    agent = CameraAgent(config, cam, source)
    port = find_free_tcp_port()
    events: list[tuple[float, bool]] = []
    lock = threading.Lock()

    def on_change(_key, alive):
        with lock:
            events.append((time.monotonic(), alive))

    with open_session(loopback_config(listen_port=port)) as watcher, \
            open_session(loopback_config(connect_ports=[port])) as session:
        watcher_sub = subscribe_alive(watcher, keys.alive_cam("lost", "cam0"), on_change)
        runner = threading.Thread(target=agent.run, args=(session,), daemon=True)
        runner.start()
        runner.join(timeout=20)
        watcher_sub.undeclare()
    assert not runner.is_alive()
    states = [alive for _, alive in events]
    # up, withdrawn while the device was gone, up again, and withdrawn at the end
    assert states[:3] == [True, False, True], states
    assert agent.counters["source_lost"] == 1 and agent.counters["published"] > 20, agent.counters
