"""`microforce bench NAME`: run one benchmark and print one JSON object.

Each benchmark lives in its package as ``<package>.bench`` with ``run(argv) -> dict``. Figures
are named with their units; timing figures come with a baseline measured in the same run
and their ratio, because these machines are shared and noisy.
"""

from __future__ import annotations

import importlib
import json
import sys
from typing import Any

from microforce.bus.cli import parser_for
from microforce.bus.process import run_main

BENCHMARKS: dict[str, str] = {
    "acquire": "microforce.acquire.bench",
    "serial": "microforce.acquire.bench_serial",
    "estimator": "microforce.estimate.bench",
    "accuracy": "microforce.estimate.bench_accuracy",
    "recorder": "microforce.record.bench",
    "replay": "microforce.record.bench_replay",
    "offline": "microforce.record.bench_offline",
    "visualize": "microforce.visualize.bench",
    "latency": "microforce.deploy.bench",
    "reconnect": "microforce.deploy.bench_reconnect",
    "soak": "microforce.deploy.bench_soak",
    "faults": "microforce.deploy.bench_faults",
}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        parser = parser_for("bench", "run a benchmark and print one JSON object")
        parser.add_argument("name", choices=sorted(BENCHMARKS))
        parser.parse_args(args)
        return 0
    name, rest = args[0], args[1:]
    if name not in BENCHMARKS:
        print(
            f"microforce bench: error: unknown benchmark {name!r}; one of: "
            f"{', '.join(sorted(BENCHMARKS))}",
            file=sys.stderr,
        )
        return 2

    def body() -> int:
        module = importlib.import_module(BENCHMARKS[name])
        result: dict[str, Any] = module.run(rest)
        print(json.dumps({"name": name, **result}))
        return 0

    return run_main("bench", body)
