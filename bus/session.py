"""Zenoh session helpers shared by every networked command.

Every command takes the same four network options (`add_zenoh_arguments`), which become one
frozen `ZenohOptions`, which becomes one `zenoh.Config` (`zenoh_config`). Zenoh's own JSON5
file (``--zenoh-config``) is the base; flags given on the command line override it.

Defaults, chosen so that nothing reaches beyond this host unless asked to:
- mode ``client``, connecting to ``tcp/127.0.0.1:7447`` (`microforce router`'s default);
- multicast scouting off (a lab network asks for it in its own config file);
- a read-only admin space in peers and routers (what `flush` asks).

These also apply under a ``--zenoh-config`` file wherever the file is silent:
- a router listens on ``tcp/127.0.0.1:7447`` and a peer nowhere, unless ``--listen`` says
  otherwise (Zenoh's default binds every interface);
- gossip scouting off: a peer links only to the endpoints it is given. With gossip on (Zenoh's
  default) peers learn each other's locators from the router and mesh directly, so data
  would flow on links nobody configured, past the router and its access control
  (deploy/README.md, "Direct links").
- ``connect/retry`` backs off to 1 s at most (Zenoh's default: 4 s), so a client whose router
  comes back resumes within about a second (`microforce bench reconnect`). Meanwhile its
  puts go nowhere; consumers count the seq gap.
- ``block/wait_before_close`` 60 s: Zenoh closes a whole transport when one BLOCK message
  waits 5 s for queue room, which silently dropped everything after a slow consumer's 5 s.
  A frozen peer is still dropped by its lease.

Shared memory is off, config file or not (``transport/shared_memory/enabled``): between the
processes of one host it lost frames to a frozen consumer (tests/e2e/test_frozen_consumer.py)
and bought nothing here, where payloads are copied bytes anyway.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh

from microforce.bus import keys
from microforce.bus.errors import ConfigError, SessionError

log = logging.getLogger("microforce")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
BLOCK_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"
ZENOH_BLOCK_WAIT_US = 5_000_000  # Zenoh's default
BLOCK_WAIT_US = 60_000_000
MODES = ("peer", "client", "router")
SHM_KEY = "transport/shared_memory/enabled"
GOSSIP_KEY = "scouting/gossip/enabled"
_ZENOH_DEFAULT_LISTEN = zenoh.Config().get_json("listen/endpoints")
"""What a config file silent on listen endpoints gets from Zenoh: every interface."""
RECONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""``connect/retry``: how often a lost router (or peer) endpoint is tried again."""


@dataclass(frozen=True)
class ZenohOptions:
    """The network part of every command's configuration."""

    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    connect_timeout_secs: float = 10.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for endpoint in (*self.connect, *self.listen):
            if "/" not in endpoint:
                raise ConfigError(
                    f"invalid endpoint {endpoint!r}: expected PROTO/ADDRESS, e.g. "
                    "tcp/127.0.0.1:7447"
                )

    def as_args(self) -> list[str]:
        """These options as command-line flags (to start a child process with them)."""
        args = ["--mode", self.mode]
        for endpoint in self.connect:
            args += ["--connect", endpoint]
        for endpoint in self.listen:
            args += ["--listen", endpoint]
        if self.config_file is not None:
            args += ["--zenoh-config", str(self.config_file)]
        return args


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    group = parser.add_argument_group("network (Zenoh)")
    group.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help=f"Zenoh session mode (default: {default_mode}, or the config file's)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default for clients: {DEFAULT_ROUTER})",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (e.g. tcp/0.0.0.0:7447 to serve a network)",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE.json5",
        help="Zenoh configuration file (Zenoh's own format); flags override it",
    )
    parser.set_defaults(_default_mode=default_mode)


def zenoh_options_from_args(args: argparse.Namespace) -> ZenohOptions:
    mode = args.mode or (None if args.zenoh_config else args._default_mode)
    if mode is None:  # the config file decides; read its mode so we know it
        mode = _mode_in_file(args.zenoh_config) or args._default_mode
    return ZenohOptions(
        mode=mode,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
    )


def _mode_in_file(path: Path) -> str | None:
    config = _load_config_file(path)
    mode = config.get_json("mode") if hasattr(config, "get_json") else None
    return json.loads(mode) if isinstance(mode, str) else None


def _load_config_file(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise ConfigError(f"--zenoh-config {path}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as error:  # zenoh raises its own ZError; keep its text on one line
        message = " ".join(str(error).split())
        raise ConfigError(f"--zenoh-config {path}: invalid Zenoh config: {message}") from error


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """Build the Zenoh config: file first, then our defaults where it is silent, then flags."""
    if options.config_file is not None:
        config = _load_config_file(options.config_file)
        from_file = True
    else:
        config = zenoh.Config()
        from_file = False

    def insert(key: str, value: object) -> None:
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as error:  # zenoh's ZError; report which setting failed
            raise ConfigError(f"zenoh config {key}={value!r}: {error}") from error

    def silent(key: str) -> bool:
        """True if neither the file nor Zenoh gives `key` a value (its JSON is null)."""
        return not from_file or config.get_json(key) == "null"

    insert("mode", options.mode)
    if not from_file:
        insert("scouting/multicast/enabled", False)
    if silent(GOSSIP_KEY):
        insert(GOSSIP_KEY, False)  # see the module docstring
    if options.connect:
        insert("connect/endpoints", list(options.connect))
    elif not from_file and options.mode == "client":
        insert("connect/endpoints", [DEFAULT_ROUTER])
    if options.listen:
        insert("listen/endpoints", list(options.listen))
    elif options.mode in ("peer", "router") and (
        not from_file or config.get_json("listen/endpoints") == _ZENOH_DEFAULT_LISTEN
    ):
        # Zenoh's default binds every interface; nothing here is served beyond this host
        # unless --listen or the config file says so. A peer listens nowhere: with scouting
        # off nobody could find a port of its own choosing anyway, and every listener is a
        # way in that does not cross the router (and its access control).
        insert("listen/endpoints", [DEFAULT_ROUTER] if options.mode == "router" else [])
    if options.mode in ("peer", "router") and not from_file:
        # Lets `flush` ask a router (or a directly linked peer) whether the data put so far
        # has arrived (read only).
        insert("adminspace", {"enabled": True, "permissions": {"read": True, "write": False}})
    if options.mode == "client":
        # Wait a bounded time for a router at start-up, then fail with a clear message,
        # and keep retrying for ever once connected (a router restart must not end us).
        if silent("connect/timeout_ms"):
            insert("connect/timeout_ms", {"client": int(options.connect_timeout_secs * 1000)})
        if silent("connect/exit_on_failure"):
            insert("connect/exit_on_failure", {"client": True})
    if silent("connect/retry"):
        insert("connect/retry", RECONNECT_RETRY)
    insert(SHM_KEY, False)  # see the module docstring
    if config.get_json(BLOCK_WAIT_KEY) == str(ZENOH_BLOCK_WAIT_US):
        insert(BLOCK_WAIT_KEY, BLOCK_WAIT_US)  # see the module docstring
    return config


def _uses_security(config: zenoh.Config, options: ZenohOptions) -> bool:
    endpoints = (*options.connect, *options.listen, config.get_json("connect/endpoints"))
    user = config.get_json("transport/auth/usrpwd/user")
    return any("tls/" in str(e) or "quic/" in str(e) for e in endpoints) or user != "null"


@contextmanager
def open_session(options: ZenohOptions) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and close it on the way out, whatever happens.

    A session that cannot be opened is a `SessionError` (exit status 1) whose one line names
    the endpoint and the fix, never Zenoh's internals (source paths, Rust error chains)."""
    config = zenoh_config(options)
    try:
        session = zenoh.open(config)
    except Exception as error:  # zenoh's ZError: unreachable router, port in use, bad TLS
        raise SessionError(_why_not_open(str(error), config, options)) from error
    try:
        yield session
    finally:
        session.close()


def _why_not_open(text: str, config: zenoh.Config, options: ZenohOptions) -> str:
    """One line for a user, from Zenoh's error text and what we asked it to do."""
    connect = list(options.connect) or _json_list(config.get_json("connect/endpoints"))
    listen = list(options.listen) or _json_list(config.get_json("listen/endpoints"))
    lowered = text.lower()
    if "address already in use" in lowered or "addrinuse" in lowered:
        where = ", ".join(listen) or "the configured listen endpoint"
        return f"cannot listen on {where}: the port is in use (give another with --listen)"
    if "cannot assign requested address" in lowered:
        where = ", ".join(listen) or "the configured listen endpoint"
        return (
            f"cannot listen on {where}: this host has no such address (give another with --listen)"
        )
    if options.mode == "client":
        where = ", ".join(connect) or DEFAULT_ROUTER
        if _uses_security(config, options):
            # A refused TLS handshake or password shows only as a timeout: say so.
            return (
                f"no router accepted us at {where} within {options.connect_timeout_secs:g} s: "
                "with TLS or a password a refusal looks like this; check the CA, the "
                "certificate and key, the router's name in its certificate, the user and "
                "password"
            )
        return (
            f"no router at {where}: start `microforce router` (or zenohd) there, or pass "
            "--connect ENDPOINT"
        )
    detail = text.splitlines()[0] if text else "unknown error"
    detail = detail.split(" at ")[0].strip().rstrip(".")  # drop Zenoh's source location
    return f"cannot open a Zenoh {options.mode} session: {detail}"


def _json_list(value: str) -> list[str]:
    try:
        parsed = json.loads(value)
    except ValueError:
        return []
    return [str(item) for item in parsed] if isinstance(parsed, list) else []


FLUSH_SECS = 10.0
"""How long `flush` waits by default. Behind a slow subscriber the tail of a BLOCK stream
waits in the queues, and the reply comes only once the router has taken it all
(tests/integration/test_slow_consumer.py drains a backlog of several seconds). The stop
timeouts of `up` and `launch` are longer than this."""


def flush(session: zenoh.Session, *, timeout_secs: float = FLUSH_SECS) -> bool:
    """Wait until what this session has put so far has reached the routers it talks to,
    and the peers it is linked to directly.

    ``session.close()`` does not flush. A query to a router's admin space (or a linked
    peer's) travels behind the data already queued on the same link, so its reply means the
    data got there (the router then delivers it whatever we do). A peer without an admin
    space does not answer, and is not waited for. Returns False if no router answered in
    time (or, with no router, no peer).
    """
    routers = list(session.info.routers_zid())
    peers = [str(zid) for zid in session.info.peers_zid()]
    if not routers and not peers:
        return False
    # Lowest priority: it leaves after everything queued at the data priorities. Every
    # query is sent before any reply is awaited, so the waits overlap.
    selectors = ([keys.ROUTER_ADMIN] if routers else []) + [keys.peer_admin(p) for p in peers]
    pending = [
        (selector, session.get(selector, timeout=timeout_secs, priority=keys.ADMIN_PRIORITY))
        for selector in selectors
    ]
    answered = {"router": 0, "peer": 0}
    for selector, replies in pending:
        for reply in replies:
            if reply.ok is not None:
                answered["router" if selector == keys.ROUTER_ADMIN else "peer"] += 1
    if routers and not answered["router"]:
        log.warning("flush: no router answered within %.1f s; the tail may be late", timeout_secs)
        return False
    return answered["router"] > 0 or answered["peer"] > 0
