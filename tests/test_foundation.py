"""The project's foundation: the logging/ folder never shadows the standard library; the CLI answers."""

import logging
import subprocess
import sys

from conftest import REPO


def test_logging_is_the_standard_library_under_pytest():
    import sysconfig
    from pathlib import Path

    assert Path(logging.__file__).resolve().is_relative_to(Path(sysconfig.get_paths()["stdlib"]).resolve())
    assert callable(logging.getLogger)
    assert not (REPO / "logging" / "__init__.py").exists()


def test_logging_is_the_standard_library_inside_a_process_started_in_the_repo():
    # cwd = repo root puts logging/ first on sys.path: the standard library must still win,
    # and every `nmpc-lbf` process checks this itself at start (check_stdlib_logging).
    code = "import logging, nmpc_log, nmpc_lbf.cli as c; c.check_stdlib_logging(); print(logging.getLogger('x').name)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "x"


def test_every_subcommand_answers_help():
    from nmpc_lbf.cli import SUBCOMMANDS

    for name in SUBCOMMANDS:
        out = subprocess.run(
            [sys.executable, "-m", "nmpc_lbf.cli", name, "--help"], cwd=REPO, capture_output=True, text=True
        )
        assert out.returncode == 0, f"nmpc-lbf {name} --help failed:\n{out.stderr}"
        assert "usage" in out.stdout.lower()
