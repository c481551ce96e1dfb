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

import logging
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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

    entries = hosts[host].get("processes", []) if isinstance(hosts[host], dict) else None
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: hosts.{host}.processes must be an array of tables")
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
        if "zenoh_config" in entry:
            config_path = Path(expand(str(entry["zenoh_config"]), where))
            if not config_path.is_absolute():
                config_path = path.parent / config_path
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
    return LaunchConfig(
        file=args.file,
        host=args.host,
        processes=host_processes(args.file, data, args.host),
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
