"""`microforce launch FILE --host NAME`: start one host's share of a deployment file.

A deployment file (TOML, see deploy/deployment.toml) says which host runs which process with
which endpoints::

    [hosts.daq]
    address = "192.0.2.11"            # how the other hosts reach this one

    [[hosts.daq.processes]]
    command = "acquire"               # a microforce command, or "zenohd"
    mode = "client"                   # optional: --mode
    connect = ["tcp/{router}:7447"]   # optional: --connect, {HOST} = that host's address
    listen = []                       # optional: --listen
    zenoh_config = "/etc/microforce/client.json5"   # optional: --zenoh-config
    args = ["--sensor", "s1"]         # the command's own flags
    restart = true                    # restart it if it fails (default true)

`launch` starts that host's processes as its children, in file order, each in its own
process group. A child that exits with a failure status is restarted after a short backoff
(not one that exits with 2, a configuration error that a restart will not fix, and at most
``--max-restarts`` times). SIGINT or SIGTERM stops the children by SIGTERM in reverse order
(bounded; SIGKILL after ``--stop-timeout``), then `launch` exits 0. It also exits when every
child has ended by itself: 0 if all ended with 0.
"""

from __future__ import annotations

import json
import logging
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from microforce.bus.cli import COMMANDS, parser_for
from microforce.bus.errors import ConfigError
from microforce.bus.process import Stopper, run_main, stop_child

log = logging.getLogger("microforce")
NOT_LAUNCHABLE = ("launch", "up", "bench")
PLACEHOLDER = re.compile(r"\{([A-Za-z0-9_.-]+)\}")
PROCESS_KEYS = {"command", "name", "mode", "connect", "listen", "zenoh_config", "args", "restart"}
RESTART_BACKOFF_SECS = 1.0
_NET_FLAGS = ("--zenoh-config", "--listen", "--connect")


@dataclass(frozen=True)
class ProcessSpec:
    """One process of a host: a name and the full argv of its command."""

    name: str
    argv: tuple[str, ...]
    restart: bool = True


@dataclass(frozen=True)
class LaunchConfig:
    file: Path
    host: str
    processes: tuple[ProcessSpec, ...]
    dry_run: bool = False
    max_restarts: int = 5
    stop_timeout_secs: float = 15.0  # longer than a child's final flush (bus.session)


def _strings(value: object, where: str) -> list[str]:
    if isinstance(value, str):
        return [value]
    if not isinstance(value, list) or not all(isinstance(v, str | int | float) for v in value):
        raise ConfigError(f"{where}: expected a string or a list of strings")
    return [str(v) for v in value]


def load_deployment(path: Path) -> dict[str, Any]:
    """Parse a deployment file; ConfigError names what is wrong."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise ConfigError(f"{path}: no such deployment file") from error
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: not a readable TOML file: {error}") from error
    hosts = data.get("hosts")
    if not isinstance(hosts, dict) or not hosts:
        raise ConfigError(f"{path}: no [hosts.NAME] table")
    return data


def host_processes(path: Path, data: dict[str, Any], host: str) -> tuple[ProcessSpec, ...]:
    """The processes that `host` runs, with placeholders and relative paths resolved."""
    hosts: dict[str, Any] = data["hosts"]
    if host not in hosts:
        raise ConfigError(f"{path}: no host {host!r}; hosts: {', '.join(sorted(hosts))}")
    expand = _expander(hosts)
    entries = _entries(path, hosts, host)
    specs: list[ProcessSpec] = []
    names: set[str] = set()
    for index, entry in enumerate(entries):
        where = f"{path}: hosts.{host}.processes[{index}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: expected a table")
        unknown = set(entry) - PROCESS_KEYS
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        command = entry.get("command")
        if command != "zenohd" and (command not in COMMANDS or command in NOT_LAUNCHABLE):
            raise ConfigError(f"{where}: command {command!r} is not a launchable command")
        name = str(entry.get("name", command))
        if name in names:
            raise ConfigError(f"{where}: two processes named {name!r}; give one a name")
        names.add(name)
        net: list[str] = []
        # zenohd spells the same three options -c, -l and -e.
        flags = ("-c", "-l", "-e") if command == "zenohd" else _NET_FLAGS
        if "mode" in entry and command != "zenohd":
            net += ["--mode", str(entry["mode"])]
        config_path = _config_path(path, entry, where, expand)
        if config_path is not None:
            net += [flags[0], str(config_path)]
        for key, flag in (("listen", flags[1]), ("connect", flags[2])):
            for endpoint in _strings(entry.get(key, []), f"{where}.{key}"):
                net += [flag, expand(endpoint, where)]
        args = [expand(a, where) for a in _strings(entry.get("args", []), f"{where}.args")]
        if command == "zenohd":
            argv = ("zenohd", *net, *args)
        else:
            argv = (sys.executable, "-m", "microforce", str(command), *args, *net)
        specs.append(ProcessSpec(name, argv, bool(entry.get("restart", True))))
    if not specs:
        raise ConfigError(f"{path}: host {host!r} runs no process")
    return tuple(specs)


def _expander(hosts: dict[str, Any]) -> Callable[[str, str], str]:
    """Replaces each ``{HOST}`` in a text by that host's address."""
    addresses = {
        name: str(entry["address"])
        for name, entry in hosts.items()
        if isinstance(entry, dict) and "address" in entry
    }

    def expand(text: str, where: str) -> str:
        def one(match: re.Match[str]) -> str:
            name = match.group(1)
            if name not in addresses:
                raise ConfigError(f"{where}: {{{name}}} names no host with an address")
            return addresses[name]

        return PLACEHOLDER.sub(one, text)

    return expand


def _entries(path: Path, hosts: dict[str, Any], host: str) -> list[Any]:
    entries = hosts[host].get("processes", []) if isinstance(hosts[host], dict) else None
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: hosts.{host}.processes must be an array of tables")
    return entries


def _config_path(
    path: Path, entry: dict[str, Any], where: str, expand: Callable[[str, str], str]
) -> Path | None:
    if "zenoh_config" not in entry:
        return None
    config_path = Path(expand(str(entry["zenoh_config"]), where))
    return config_path if config_path.is_absolute() else path.parent / config_path


def check_direct_links(path: Path, data: dict[str, Any], host: str) -> None:
    """Refuse a peer that listens, in a deployment whose router enforces access control,
    unless the peer enforces it too (deploy/README.md, "Direct links").

    Links to a peer's listener do not cross the router, so the router's ACL never sees what
    flows on them: anyone who can link there could put adc into an estimator, or read its
    force. Such a peer must authenticate every link (mutual TLS, or user/password) and apply
    access control itself, with gossip off (which would let peers link on their own).
    Another host's zenoh_config that is not on this host is left out (keep a deployment's
    files together, as deploy/ does, and every host checks the whole deployment); `host`'s
    own must be here."""
    hosts: dict[str, Any] = data["hosts"]
    expand = _expander(hosts)
    routers: list[Path] = []
    listeners: list[tuple[str, str, list[str], zenoh.Config | None]] = []
    for name in hosts:
        for index, entry in enumerate(_entries(path, hosts, name)):
            if not isinstance(entry, dict):
                continue  # host_processes says what is wrong with it
            where = f"{path}: hosts.{name}.processes[{index}]"
            config_path = _config_path(path, entry, where, expand)
            config = None
            if config_path is not None:
                if name != host and not config_path.is_file():
                    continue  # another host's own file
                config = _read_zenoh_config(config_path, where)
            mode = (
                entry.get("mode")
                or _json(config, "mode")
                or ("router" if entry.get("command") in ("router", "zenohd") else "client")
            )
            if mode == "router" and config is not None and _json(config, ACL_ENABLED):
                assert config_path is not None
                routers.append(config_path)
            if mode != "peer":
                continue
            listen = [expand(e, where) for e in _strings(entry.get("listen", []), where)]
            if not listen and config is not None:
                from_file = _json(config, "listen/endpoints")
                listen = [str(e) for e in from_file] if isinstance(from_file, list) else []
            if listen:
                listeners.append((where, str(entry.get("command")), listen, config))
    if not routers:
        return
    for where, command, listen, config in listeners:
        problem = _unguarded(listen, config)
        if problem is not None:
            raise ConfigError(
                f"{where}: {command} listens on {', '.join(listen)} as a Zenoh peer, in a "
                f"deployment whose router enforces access control ({routers[0].name}): links "
                f"to that listener do not cross the router, so its ACL never sees them, and "
                f"{problem}. Give it a zenoh_config with mutual TLS and its own "
                "access_control (deploy/peer-estimator-acl-mtls.json5), or run it as a client"
            )


ACL_ENABLED = "access_control/enabled"


def _unguarded(listen: list[str], config: zenoh.Config | None) -> str | None:
    """What leaves a peer's listener open, or None if it is guarded."""
    if config is None:
        return "it has no zenoh_config of its own"
    if not _json(config, ACL_ENABLED):
        return "its zenoh_config has no access_control"
    if _json(config, "scouting/gossip/enabled") is True:
        return "its zenoh_config turns gossip on"
    secure = all(e.split("/", 1)[0] in ("tls", "quic") for e in listen)
    mtls = secure and _json(config, "transport/link/tls/enable_mtls") is True
    if not mtls and _json(config, "transport/auth/usrpwd/dictionary_file") is None:
        return "its zenoh_config authenticates no link (mutual TLS, or user/password)"
    return None


def _read_zenoh_config(config_path: Path, where: str) -> zenoh.Config:
    if not config_path.is_file():
        raise ConfigError(f"{where}: zenoh_config {config_path}: no such file")
    try:
        return zenoh.Config.from_file(str(config_path))
    except zenoh.ZError as error:  # keep its text on one line
        message = " ".join(str(error).split())
        raise ConfigError(f"{where}: zenoh_config {config_path}: {message}") from error


def _json(config: zenoh.Config | None, key: str) -> Any:
    if config is None:
        return None
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):  # a key Zenoh's schema does not have
        return None


def parse_args(argv: list[str] | None) -> LaunchConfig:
    parser = parser_for("launch", "start one host's share of a deployment file")
    parser.add_argument("file", type=Path, metavar="FILE.toml", help="the deployment file")
    parser.add_argument("--host", required=True, help="which host's processes to start")
    parser.add_argument(
        "--dry-run", action="store_true", help="print the commands instead of running them"
    )
    parser.add_argument(
        "--max-restarts",
        type=int,
        default=5,
        metavar="N",
        help="restarts of a failing child before giving up on it (default 5)",
    )
    parser.add_argument(
        "--stop-timeout",
        type=float,
        default=15.0,
        metavar="SECS",
        help="how long a child may take to stop after SIGTERM (default 15)",
    )
    args = parser.parse_args(argv)
    if args.max_restarts < 0 or args.stop_timeout <= 0:
        raise ConfigError("--max-restarts must be >= 0 and --stop-timeout > 0")
    data = load_deployment(args.file)
    processes = host_processes(args.file, data, args.host)
    check_direct_links(args.file, data, args.host)
    return LaunchConfig(
        file=args.file,
        host=args.host,
        processes=processes,
        dry_run=args.dry_run,
        max_restarts=args.max_restarts,
        stop_timeout_secs=args.stop_timeout,
    )


@dataclass
class Child:
    spec: ProcessSpec
    popen: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    restart_at: float | None = None
    done: bool = False
    statuses: list[int] = field(default_factory=list)


def _start(child: Child) -> None:
    from microforce.deploy.up import _die_with_parent

    argv = list(child.spec.argv)
    if argv[0] == "zenohd":
        found = shutil.which("zenohd")
        if found is None:
            raise ConfigError("zenohd is not on PATH (cargo install zenohd, see deploy/README)")
        argv[0] = found
    child.popen = subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        start_new_session=True,  # a Ctrl-C reaches launch only; it stops the children in order
        preexec_fn=_die_with_parent,  # noqa: PLW1509 - only prctl, no threads involved
    )
    child.restart_at = None
    log.info("started %s (pid %d)", child.spec.name, child.popen.pid)


def _stop(child: Child, timeout_secs: float) -> None:
    proc = child.popen
    if proc is None or proc.poll() is not None:
        return
    status = stop_child(proc, timeout_secs, name=child.spec.name)
    log.info("%s stopped (status %s)", child.spec.name, status)


def _reap(child: Child, config: LaunchConfig) -> None:
    """Note a child that has exited; schedule its restart if it failed and may restart."""
    proc = child.popen
    if proc is None or child.done or child.restart_at is not None:
        return
    status = proc.poll()
    if status is None:
        return
    child.statuses.append(status)
    if status == 0:
        log.info("%s finished", child.spec.name)
        child.done = True
    elif status == 2 or not child.spec.restart or child.restarts >= config.max_restarts:
        why = "a configuration error" if status == 2 else f"{child.restarts} restart(s) made"
        log.error("%s exited with status %d (%s); not restarting it", child.spec.name, status, why)
        child.done = True
    else:
        child.restarts += 1
        child.restart_at = time.monotonic() + RESTART_BACKOFF_SECS
        log.error(
            "%s exited with status %d; restarting it (%d/%d)",
            child.spec.name,
            status,
            child.restarts,
            config.max_restarts,
        )


def run(config: LaunchConfig) -> int:
    if config.dry_run:
        for spec in config.processes:
            print(f"{spec.name}: {shlex.join(spec.argv)}")
        return 0
    stopper = Stopper().install()
    children = [Child(spec) for spec in config.processes]
    log.info("host %s: %d process(es) from %s", config.host, len(children), config.file)
    try:
        for child in children:
            if stopper.requested:
                break
            _start(child)
        while not stopper.requested:
            for child in children:
                _reap(child, config)
                if child.restart_at is not None and time.monotonic() >= child.restart_at:
                    _start(child)
            if all(c.done for c in children):
                break
            stopper.sleep(0.1)
    finally:
        for child in reversed(children):
            _stop(child, config.stop_timeout_secs)
        stopper.restore()
    if stopper.requested:
        return 0
    failed = [c.spec.name for c in children if c.statuses and c.statuses[-1] != 0]
    if failed:
        log.error("failed: %s", ", ".join(failed))
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main("launch", lambda: run(parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
