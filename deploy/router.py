"""`microforce router`: a Zenoh router (the same Rust core as zenohd) for hosts without zenohd.

Listens on tcp/127.0.0.1:7447 unless told otherwise (--listen or a --zenoh-config file, e.g.
deploy/router-lab.json5 for a lab network).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from microforce.bus.cli import parser_for
from microforce.bus.process import Stopper, liveliness_token, run_main, short_slice
from microforce.bus.session import (
    ZenohOptions,
    add_zenoh_arguments,
    open_session,
    zenoh_options_from_args,
)

log = logging.getLogger("microforce")


@dataclass(frozen=True)
class RouterConfig:
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(mode="router"))


def parse_args(argv: list[str] | None) -> RouterConfig:
    parser = parser_for("router", "a Zenoh router for hosts without zenohd")
    add_zenoh_arguments(parser, default_mode="router")
    options = zenoh_options_from_args(parser.parse_args(argv))
    if options.mode != "router":
        parser.error(f"--mode must be router for the router, got {options.mode}")
    return RouterConfig(zenoh=options)


def run(config: RouterConfig) -> int:
    stopper = Stopper().install()
    short_slice()  # it forwards the live path in the router topology (bus.process)
    try:
        with open_session(config.zenoh) as session, liveliness_token(session, "router"):
            where = ", ".join(config.zenoh.listen) or "the endpoints of its config"
            log.info("router %s listening on %s", session.zid(), where)
            while stopper.sleep(3600):
                pass
    finally:
        stopper.restore()
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("router", lambda: run(parse_args(argv)))


if __name__ == "__main__":
    import sys

    sys.exit(main())
