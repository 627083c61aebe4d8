"""`handtrack-router`: a Zenoh router for a rig spread over several machines.

Peers do not forward traffic for other peers; across machines run one router that every
camera, fusion and recorder host can reach, and connect them to it (zenohd is not on PyPI,
so this is a router-mode session of zenoh-python):

    handtrack-router --listen tcp/0.0.0.0:7447
    camera-agent --id cam0 --source sim --zenoh-mode client --connect tcp/ROUTER:7447

Configuration: deploy/zenoh/router.json5 (pass it with --zenoh-config); flags override it.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading

from common.config import ConfigError
from common.transport import add_zenoh_args, open_session, zenoh_config_from_args
from services.cli import ArgumentParser, console_main, log_level
from services.lifecycle import stop_on_signals

log = logging.getLogger("handtrack-router")
# Zenoh logs each denied message at trace level under this target ("... is unauthorized to Put").
ACL_DENIALS_LOG = "zenoh::net::routing::interceptor::access_control=trace"


@console_main("handtrack-router")
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="handtrack-router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--log-level", type=log_level, default="INFO", help="DEBUG, INFO, WARNING (INFO)")
    p.add_argument("--zenoh-log", default=None, metavar="FILTER",
                   help="Zenoh's own log, as a RUST_LOG filter (default: $RUST_LOG, else errors only). "
                        "Access-control denials are logged at trace: "
                        f"--zenoh-log {ACL_DENIALS_LOG}")
    add_zenoh_args(p)
    args = p.parse_args(argv)
    if args.zenoh_mode is None:
        args.zenoh_mode = "router"
    if not args.listen and args.zenoh_config is None:
        args.listen = ["tcp/0.0.0.0:7447"]
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    import zenoh

    if args.zenoh_log:
        os.environ["RUST_LOG"] = args.zenoh_log
    zenoh.init_log_from_env_or("error")
    try:
        conf = zenoh_config_from_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"handtrack-router: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    stop_on_signals(stop, log)
    with open_session(conf) as session:
        log.info("router %s listening on %s", session.zid(), args.listen or "(config file)")
        stop.wait()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
