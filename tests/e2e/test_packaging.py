"""The installed distribution is one package, `microforce`: it installs into a fresh
environment beside distributions named after our folders (PyPI has `record`, `bus`, ...)."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.e2e


def build_wheel(project: Path, name: str, out: Path) -> Path:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(out), str(project)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    return next(out.glob(f"{name}-*.whl"))


def other_record(tmp_path: Path) -> Path:
    """A distribution named `record` with a top-level package `record`, as on PyPI."""
    project = tmp_path / "record"
    (project / "record").mkdir(parents=True)
    (project / "record" / "__init__.py").write_text('WHO = "the other record"\n')
    (project / "pyproject.toml").write_text(
        textwrap.dedent(
            """\
            [build-system]
            requires = ["hatchling"]
            build-backend = "hatchling.build"

            [project]
            name = "record"
            version = "9.9"
            """
        )
    )
    return project


def test_microforce_and_a_distribution_named_record_install_and_import_side_by_side(
    tmp_path: Path,
) -> None:
    wheels = tmp_path / "wheels"
    mine = build_wheel(ROOT, "microforce", wheels)
    theirs = build_wheel(other_record(tmp_path), "record", wheels)
    env = tmp_path / "fresh"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(env)], check=True, timeout=120
    )
    python = env / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet", "--no-deps",
         str(mine), str(theirs)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    # Our dependencies (numpy, zenoh, ...) come from this environment's site-packages, read
    # as a plain path: its .pth files (the editable install of this tree) are not run.
    fresh_site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True, timeout=60,
        ).stdout.strip()
    )  # fmt: skip
    (fresh_site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    probe = textwrap.dedent(
        """\
        import importlib.util, record, microforce
        from microforce import decode_frame, encode_frame, Frame, FrameError
        import microforce.record
        assert record.WHO == "the other record", record.__file__
        assert microforce.record.load is not None
        assert "fresh" in microforce.__file__, microforce.__file__
        for name in ("bus", "acquire", "estimate", "visualize", "deploy"):
            assert importlib.util.find_spec(name) is None, name
        print("ok")
        """
    )
    result = subprocess.run(
        [str(python), "-c", probe], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
