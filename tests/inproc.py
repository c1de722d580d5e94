"""Run ``robcal`` in the test's own process: ``robcal.cli.main([...])`` with pytest's ``capsys``.

For the end-to-end tests whose command stops before the procedure moves anything (a pre-flight
refusal, a refused connection) or that talk to a mock started elsewhere (``robot read/move``):
the exit code and the text on stdout/stderr are what the same command prints in a child process
(cli.main prints ``robcal: error: ...`` and returns the exit code; it never calls sys.exit), so
they are asserted the same way, without a Python start-up and robcal's imports per command. A
dry-run still starts its mocks in a child process; ur_rtde still runs in the driver's worker.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from robcal.cli import main


@dataclass
class CliResult:
    """What ``subprocess.run`` would give: ``returncode``, ``stdout``, ``stderr``."""

    returncode: int
    stdout: str
    stderr: str


def robcal_inproc(capsys: Any, *args: str) -> CliResult:
    """``robcal ARGS`` through cli.main in this process; its output captured by ``capsys``."""
    capsys.readouterr()  # drop what came before
    code = main(list(args))
    out, err = capsys.readouterr()
    return CliResult(int(code), out, err)
