"""The `microforce` command: one subcommand per process or tool.

Each subcommand lives in its own package and has its own ``main(argv) -> int`` (also reached
as ``python -m PACKAGE``); this module only dispatches to it, importing nothing until needed.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import sys
from typing import NoReturn

COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("microforce.deploy.router", "a Zenoh router for hosts without zenohd"),
    "acquire": ("microforce.acquire.cli", "the ADC front end of one sensor (sim, file, serial)"),
    "estimate": (
        "microforce.estimate.cli",
        "the Kalman estimator (live, or --input/--output offline)",
    ),
    "record": ("microforce.record.cli", "record microforce keys to an MCAP file"),
    "replay": ("microforce.record.replay", "publish a recording back onto Zenoh"),
    "export": ("microforce.record.export", "recorded streams as NPZ, CSV or a Foxglove MCAP"),
    "recover": ("microforce.record.recover", "salvage a recording whose writer died"),
    "info": ("microforce.record.info", "what a recording holds: streams, counts, rates, gaps"),
    "cat": ("microforce.record.cat", "a recording's messages as lines"),
    "filter": ("microforce.record.filter", "a time window or some keys of a recording"),
    "merge": ("microforce.record.merge", "recordings (rotated segments) back into one"),
    "foxglove": (
        "microforce.visualize.foxglove_bridge",
        "the live streams on a Foxglove WebSocket server",
    ),
    "visualize": ("microforce.visualize.cli", "the Rerun visualiser (live, or --input FILE.mcap)"),
    "up": ("microforce.deploy.up", "the whole pipeline on this host (the demo)"),
    "status": ("microforce.deploy.status", "live processes and streams, rates and losses"),
    "launch": ("microforce.deploy.launch", "start one host's share of a deployment file"),
    "identify": ("microforce.estimate.identify", "identify the cantilever model from a recording"),
    "characterize": ("microforce.estimate.characterize", "characterise the noise from a recording"),
    "tare": ("microforce.estimate.tare", "zero the force offset"),
    "report": ("microforce.visualize.report", "the paper's figures and table for a recording"),
    "bench": ("microforce.bus.bench", "run a benchmark and print one JSON object"),
}


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (``microforce CMD: error: ...``) and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def parser_for(command: str, description: str) -> ArgumentParser:
    return ArgumentParser(prog=f"microforce {command}", description=description)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        lines = [
            "usage: microforce COMMAND [OPTIONS]  (microforce COMMAND --help for its options)",
            "",
        ]
        lines += [f"  {name:<13} {summary}" for name, (_module, summary) in COMMANDS.items()]
        with contextlib.suppress(BrokenPipeError):  # `microforce --help | head`
            print("\n".join(lines), flush=True)
        return 0 if args else 2
    if args[0] == "--version":
        from importlib.metadata import version

        print(f"microforce {version('microforce')}")
        return 0
    command, rest = args[0], args[1:]
    if command not in COMMANDS:
        print(
            f"microforce: error: unknown command {command!r}; one of: {', '.join(COMMANDS)}",
            file=sys.stderr,
        )
        return 2
    module = importlib.import_module(COMMANDS[command][0])
    whole_process = argv is None  # the console script, `python -m microforce`; not a test
    if whole_process:
        # What the imports built (numba's typing registries, scipy's, matplotlib's: hundreds
        # of thousands of objects) lives as long as the process: frozen, the collector's full
        # passes during the run, and its last one at exit, no longer walk it (~0.15 s of an
        # offline command's start-up and exit).
        gc.freeze()
    result: int = module.main(rest)
    if whole_process:
        gc.freeze()  # and what the command left behind: the exit does not collect it either
    return result


if __name__ == "__main__":
    sys.exit(main())
