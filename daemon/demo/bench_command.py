"""``ftbridge bench``: run the repository's benchmarks (``bench/run_all.py``).

The benchmarks are not part of the installed package: they start ``ftbridge sim``,
``ftbridge run`` and a subscriber as processes, compare against filterpy and scipy, and
write ``bench/results.json`` and ``bench/RESULTS.md`` into the checkout. This command finds
``bench/run_all.py`` in the given folder (the current directory by default, i.e. the
repository root) and runs it with this interpreter, so it measures the installed package.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from ftbridge.daemon.lifeline import child_environment
from ftbridge.errors import ConfigError

#: The script, relative to the repository root.
RUNNER = Path("bench") / "run_all.py"


@dataclass(frozen=True)
class BenchOptions:
    """What ``ftbridge bench`` was asked to run."""

    repository: Path = Path()
    #: Seconds per end-to-end mode; None: the runner's default (20 s).
    e2e_duration_s: float | None = None
    #: The issue's full setting (60 s per mode).
    full: bool = False


def bench_command_line(options: BenchOptions) -> list[str]:
    """The runner's command line for ``options``.

    Raises
    ------
    ConfigError
        If the folder holds no ``bench/run_all.py``, or the duration is not positive.
    """
    runner = options.repository / RUNNER
    if not runner.is_file():
        raise ConfigError(
            f"no {RUNNER} under {str(options.repository.resolve())!r}: the benchmarks live in "
            "the repository, not in the installed package; run `ftbridge bench` from the "
            "repository root or pass --repository"
        )
    command = [sys.executable, str(runner)]
    if options.full:
        command.append("--full")
    elif options.e2e_duration_s is not None:
        if not options.e2e_duration_s >= 3.0:
            raise ConfigError(f"--duration: expected seconds >= 3, got {options.e2e_duration_s}")
        command += ["--e2e-duration", str(options.e2e_duration_s)]
    return command


def run_bench(options: BenchOptions) -> int:
    """Run the benchmarks; returns the runner's exit code.

    The runner, and the processes it starts, die with this command
    (:mod:`ftbridge.daemon.lifeline`).
    """
    command = bench_command_line(options)
    return subprocess.run(command, env=child_environment(), check=False).returncode
