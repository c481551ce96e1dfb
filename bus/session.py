"""Zenoh session helpers shared by every networked command.

Every command takes the same four network options (`add_zenoh_arguments`), which become one
frozen `ZenohOptions`, which becomes one `zenoh.Config` (`zenoh_config`). Zenoh's own JSON5
file (``--zenoh-config``) is the base; flags given on the command line override it.

Defaults, chosen so that nothing reaches beyond this host unless asked to:
- mode ``client``, connecting to ``tcp/127.0.0.1:7447`` (`microforce router`'s default);
- multicast scouting off (a lab network asks for it in its own config file);
- peers and routers listen on 127.0.0.1 only unless ``--listen`` says otherwise.

Reconnection (measured with eclipse-zenoh 1.10.2, see deploy/README.md): a client whose
router dies keeps its subscribers, publishers and liveliness tokens and re-declares them when
it reconnects; its puts meanwhile return at once (nothing routes them: those frames are lost,
and consumers count the seq gap). How soon it reconnects is set by ``connect/retry``: Zenoh's
default backs off to 4 s between attempts (up to 4 s of waiting; 2.7-3.0 s measured); ours
caps it at 1 s (0.16-0.47 s measured, `microforce bench reconnect`), so a pipeline resumes
within about a second of its router's return.
These defaults also apply under a ``--zenoh-config`` file wherever the file is silent.

Shared memory off (``transport/shared_memory/enabled``), config file or not. With it on
(Zenoh's default), payloads of 3 KB and more (adc frames are) travel between the processes
of one host in SHM buffers, and a consumer frozen for 7 s lost 13-46 frames and got others
thousands of frames early (tests/e2e/test_frozen_consumer.py fails with it on). It buys
nothing here, where payloads are copied bytes; and its lazy start-up stalled an early put
5-7 ms and left two watchdog threads waking every 50 ms in every process.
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

from microforce.bus.errors import ConfigError

log = logging.getLogger("microforce")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
BLOCK_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"
ZENOH_BLOCK_WAIT_US = 5_000_000  # Zenoh's default
BLOCK_WAIT_US = 60_000_000
MODES = ("peer", "client", "router")
SHM_KEY = "transport/shared_memory/enabled"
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
    if options.connect:
        insert("connect/endpoints", list(options.connect))
    elif not from_file and options.mode == "client":
        insert("connect/endpoints", [DEFAULT_ROUTER])
    if options.listen:
        insert("listen/endpoints", list(options.listen))
    elif not from_file and options.mode in ("peer", "router"):
        # Zenoh's default binds every interface; nothing here is served beyond this host
        # unless --listen or the config file says so.
        default = "tcp/127.0.0.1:7447" if options.mode == "router" else "tcp/127.0.0.1:0"
        insert("listen/endpoints", [default])
    if options.mode == "router" and not from_file:
        # Lets clients' `flush` ask the router whether their data has arrived (read only).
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
    insert(SHM_KEY, False)  # see the module docstring: with it on, frames were lost
    if config.get_json(BLOCK_WAIT_KEY) == str(ZENOH_BLOCK_WAIT_US):
        # Zenoh closes a whole transport when one BLOCK message waits 5 s for queue room:
        # a consumer slower than its publisher for 5 s then lost everything after, silently
        # (measured: 2987 of 20000 frames). A frozen peer is still dropped by its lease.
        insert(BLOCK_WAIT_KEY, BLOCK_WAIT_US)
    return config


def _uses_security(config: zenoh.Config, options: ZenohOptions) -> bool:
    endpoints = (*options.connect, *options.listen, config.get_json("connect/endpoints"))
    user = config.get_json("transport/auth/usrpwd/user")
    return any("tls/" in str(e) or "quic/" in str(e) for e in endpoints) or user != "null"


@contextmanager
def open_session(options: ZenohOptions) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and close it on the way out, whatever happens."""
    config = zenoh_config(options)
    try:
        session = zenoh.open(config)
    except Exception as error:  # zenoh's ZError: unreachable router, port in use, bad TLS
        message = " ".join(str(error).split())
        where = ", ".join(options.connect or options.listen) or "the configured endpoints"
        if _uses_security(config, options):
            # A refused TLS handshake or password shows only as a timeout: say so.
            message += (
                " (with TLS or a password, a refusal looks like this timeout: check the CA,"
                " the certificate and key, the router's name in its certificate, the user"
                " and password)"
            )
        raise ConfigError(
            f"cannot open a Zenoh {options.mode} session ({where}): {message}"
        ) from error
    try:
        yield session
    finally:
        session.close()


FLUSH_SECS = 10.0
"""How long `flush` waits by default. Behind a slow subscriber the tail of a BLOCK stream
waits in the queues, and the reply comes only once the router has taken it all: 2 s lost
311 of 3000 frames of tests/integration/test_slow_consumer.py (an ~11 MB backlog, ~7.5 s to
drain) once shared memory was off. Stop timeouts (`up`, `launch`) are longer than this."""


def flush(session: zenoh.Session, *, timeout_secs: float = FLUSH_SECS) -> bool:
    """Wait until what this session has put so far has reached the routers it talks to.

    ``session.close()`` does not flush. A query to the routers' admin space travels behind
    the data already queued on the same links, so its reply means the data got there (the
    router then delivers it whatever we do). Returns False if no router answered in time
    (peer mode, or a router that does not answer admin queries).
    """
    if not list(session.info.routers_zid()):
        return False
    answered = 0
    # Lowest priority: it leaves after everything queued at the data priorities.
    replies = session.get("@/*/router", timeout=timeout_secs, priority=zenoh.Priority.BACKGROUND)
    for reply in replies:
        if reply.ok is not None:
            answered += 1
    if not answered:
        log.warning("flush: no router answered within %.1f s; the tail may be late", timeout_secs)
    return answered > 0
