"""Service lifecycle shared by the console scripts: stop cleanly on SIGINT / SIGTERM."""

from __future__ import annotations

import logging
import signal
import threading


def stop_on_signals(stop_event: threading.Event, log: logging.Logger) -> None:
    """SIGINT and SIGTERM set `stop_event`; the service's loop finishes and closes its session."""

    def _stop(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop_event.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)


def stop_processes(procs, timeout_s: float = 15.0) -> dict[int, int | str]:
    """SIGTERM every running child, wait for each, SIGKILL what does not stop in time.
    Returns pid -> exit code (or "killed")."""
    import subprocess

    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes: dict[int, int | str] = {}
    for p in procs:
        try:
            codes[p.pid] = p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes[p.pid] = "killed"
    return codes
