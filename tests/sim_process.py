"""``ftbridge sim`` and ``ftbridge run`` as child processes, for the end-to-end tests.

:class:`SimLauncher` starts ``ftbridge sim`` with the given flags, reads where its emulators
listen from what it prints, and rebuilds the same world in the test process (same
scenario, seed, effects and clock origin) so samples can be compared with the truth.
:class:`Daemon` starts ``ftbridge run`` on a configuration (:func:`daemon_config`) and waits
for the lines that say where it serves.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

FTBRIDGE = str(Path(sys.executable).with_name("ftbridge"))


@dataclass
class SimProcess:
    """A running ``ftbridge sim`` and what it printed about itself."""

    process: subprocess.Popen[str]
    lines: list[str]
    world: World

    def stop(self) -> dict[str, dict[str, str]]:
        """SIGTERM, wait for a clean exit, and return the emulators' final counters."""
        self.process.send_signal(signal.SIGTERM)
        out, err = self.process.communicate(timeout=30)
        assert self.process.returncode == 0, err
        assert "ftbridge sim: stopped" in out
        counters: dict[str, dict[str, str]] = {}
        for line in out.splitlines():
            words = line.split()
            if words[:1] == ["stats"]:
                counters[words[1]] = dict(w.split("=", 1) for w in words[2:])
        return counters

    def address(self, pattern: str) -> tuple[str, int]:
        """The ``(host, port)`` of the first printed line matching ``pattern``."""
        for line in self.lines:
            match = re.search(pattern, line)
            if match:
                return match.group(1), int(match.group(2))
        raise AssertionError(f"{pattern!r} not in the sim's output: {self.lines}")

    def value(self, pattern: str) -> float:
        """A number the sim printed, captured by the one group of ``pattern``."""
        match = re.search(pattern, " ".join(self.lines))
        assert match, (pattern, self.lines)
        return float(match.group(1))


def netft_records_lost(counters: Mapping[str, str]) -> int:
    """Records the Net F/T emulator produced or owed and never delivered, from its final
    counters (:meth:`SimProcess.stop`): skipped by a fault hook, lost by a starved sender or
    to a restart of the stream, refused by the kernel. A client's ``ft_sequence`` gaps
    beyond these were lost on its side."""
    names = ("records_skipped", "late_records", "restart_lost_records", "refused_records")
    return sum(int(counters[name]) for name in names)


def daemon_config(
    directory: Path,
    sim: SimProcess,
    *,
    cell: str,
    robot: bool = False,
    tracker_port: int | None = None,
    rdt_port: int | None = None,
    extra: str = "",
) -> Path:
    """A daemon configuration for the sim's ports, with the sim's true calibration stored
    in ``directory/state``; ``tracker_port`` and ``rdt_port`` put something (a relay)
    between the daemon and those emulators."""
    truth = sim.world.truth
    state = directory / "state"
    CalibrationStore(state).replace(
        Calibration(truth.payload, truth.A_F_S, truth.A_LT_B, truth.A_T_S, source="truth"),
        expected_version=0,
    )
    host, rdt = sim.address(r"netft rdt udp://([\d.]+):(\d+)")
    _, http = sim.address(r"http://([\d.]+):(\d+)")
    _, emscon = sim.address(r"emscon tcp://([\d.]+):(\d+)")
    path = directory / "ftbridge.toml"
    path.write_text(
        f"""
[cell]
name = "{cell}"
[state]
dir = "{state}"
[output]
encoding = "json"
[netft]
host = "{host}"
rdt_port = {rdt if rdt_port is None else rdt_port}
http_port = {http}
[tracker]
host = "{host}"
port = {emscon if tracker_port is None else tracker_port}
[robot]
enabled = {"true" if robot else "false"}
{extra}
"""
    )
    return path


class SimLauncher:
    """Starts ``ftbridge sim`` processes and kills whatever a failed test left running."""

    def __init__(self) -> None:
        self._processes: list[subprocess.Popen[str]] = []

    def start(self, *args: str, seed: int = 4, effects: tuple[str, ...] = ()) -> SimProcess:
        """``ftbridge sim --seed SEED [--effect E ...] ARGS``, once it says ``ready``."""
        effect_args = [a for e in effects for a in ("--effect", e)]
        process = subprocess.Popen(
            [FTBRIDGE, "sim", "--seed", str(seed), "--duration", "180", *effect_args, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._processes.append(process)
        assert process.stdout is not None
        lines: list[str] = []
        for line in process.stdout:
            lines.append(line.strip())
            if line.strip() == "ready":
                break
        else:
            raise AssertionError(f"ftbridge sim ended early: {lines}")
        match = re.search(r"world clock starts at monotonic ([0-9.e+]+) s", lines[0])
        assert match, lines
        scenario = load_scenario("paper")
        for effect in effects:
            scenario = scenario.with_effect(effect)
        world = World(scenario, seed=seed, start_s=float(match.group(1)))
        return SimProcess(process, lines, world)

    def close(self) -> None:
        """Kill and reap every process still running."""
        for process in self._processes:
            if process.poll() is None:
                process.kill()
            process.communicate(timeout=30)


#: The line ``ftbridge run`` prints when its zenoh session listens.
ENDPOINT_LINE = r"on (tcp/127\.0\.0\.1:\d+)"


class Daemon:
    """``ftbridge run --config CONFIG`` as a child process, listening on a free loopback port.

    Parameters
    ----------
    config : Path
        The daemon's configuration.
    env : mapping of str to str, optional
        The child's environment (default: this process's).
    wait_for : tuple of str
        Regular expressions the daemon's log must have matched, in any order, before the
        constructor returns; :attr:`found` holds each one's first group. The endpoint line
        is always among them (:attr:`endpoint`).
    """

    def __init__(
        self,
        config: Path,
        env: Mapping[str, str] | None = None,
        wait_for: tuple[str, ...] = (),
    ) -> None:
        self.process = subprocess.Popen(
            [FTBRIDGE, "run", "--config", str(config), "--listen", "tcp/127.0.0.1:0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert self.process.stderr is not None
        patterns = {ENDPOINT_LINE, *wait_for}
        self.log: list[str] = []
        self.found: dict[str, str] = {}
        for line in self.process.stderr:
            self.log.append(line.strip())
            for pattern in patterns - set(self.found):
                match = re.search(pattern, line)
                if match:
                    self.found[pattern] = match.group(1)
            if set(self.found) == patterns:
                break
        else:
            self.process.kill()
            self.process.communicate()
            missing = sorted(patterns - set(self.found))
            raise AssertionError(f"ftbridge run did not print {missing}: {self.log}")
        self.endpoint = self.found[ENDPOINT_LINE]

    def stop(self) -> str:
        """Stop the daemon with SIGTERM; its remaining log (it must exit with 0)."""
        self.process.send_signal(signal.SIGTERM)
        _, err = self.process.communicate(timeout=30)
        assert self.process.returncode == 0, err
        return err
