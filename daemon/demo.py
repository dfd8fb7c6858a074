"""``ftbridge demo``: the paper's experiment on the virtual cell, from identification to use.

What runs, all on loopback, each in its own process:

- ``ftbridge sim --scenario paper``: the virtual cell; every port chosen by the OS and read
  back from what it prints, with the scenario clock's origin;
- ``ftbridge run`` on a configuration built in code (:func:`demo_config`) and written to a
  temporary state folder: Net F/T and tracker at the sim's ports, the robot's EGM stream
  into a UDP port the daemon binds (``--egm-port``, else a free one chosen first and given
  to the sim as ``--egm-to``; the tracker gives the pose, as in the paper),
  ``srv/calibration`` set allowed, recording on;
- this process: a zenoh subscriber to ``wrench/raw``, ``wrench/compensated`` and
  ``pose/sensor``, and the story told from them.

The daemon is a child process, not a thread here: together, daemon and subscriber need
most of one core, and in one interpreter the zenoh callbacks would take the lock the
daemon's receive threads wait for -- late tracker samples are stale poses. Both children
get a session of their own, so a Ctrl-C reaches the demo alone and it stops them in order
(daemon, then sim); the sim's ``--duration`` ends it should the demo be killed.

The story, on the scenario's clock (seconds into its program):

1. identification (0-94 s): the zero point at sensor Z-down, the flip, 16 tilted poses.
   The daemon starts with the scenario's mounts as frames and a placeholder payload, so
   it serves the sensor pose (``pose/sensor``, from the tracker) while the payload is still
   unknown. The demo reports the dwell windows of that pose stream as they pass, and after
   the last one identifies the payload from the raw wrench and poses it received -- the
   joint least squares of :func:`~ftbridge.estimator.identification.identify_dataset`, the
   paper's own procedure beside it -- prints it next to the scenario's truth, and puts it
   into use with ``srv/calibration``.
2. free rotation (94-154 s, the paper's Fig. 7): one line a second -- the raw force, its
   swing so far, the largest compensated force and torque of that second, and for scale
   the payload's inertial load then (scenario truth: what gravity compensation leaves in).
3. the summary over the rotation between its ramps in and out (raw swing; compensated
   RMS and maximum, over all samples and without the stale-pose episodes a busy machine
   causes), ``summary.json``, the recording and a PNG of raw against compensated wrench,
   in the output folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any, TextIO

import numpy as np
import zenoh
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.config import (
    CellConfig,
    Config,
    NetFtSection,
    OutputConfig,
    RecordSection,
    RobotSection,
    ServicesSection,
    StateConfig,
    TrackerSection,
)
from ftbridge.daemon.identify_command import write_json_atomically
from ftbridge.daemon.messages import (
    Flag,
    MessageDecodeError,
    PayloadEncoding,
    SensorPose,
    WrenchSample,
    decode,
)
from ftbridge.daemon.outputs import cell_prefix
from ftbridge.daemon.plot import PlotError, WrenchTrace, plot_raw_vs_compensated
from ftbridge.daemon.zenoh_session import open_session
from ftbridge.errors import ConfigError, FtBridgeError
from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable
from ftbridge.estimator.dwell import find_dwell_windows
from ftbridge.estimator.frames import mean_rotation, pose_from_xyz_quat
from ftbridge.estimator.gravity import MIN_POSES_JOINT, PayloadFit
from ftbridge.estimator.identification import Identification, identify_dataset
from ftbridge.estimator.kalman import filter_characteristics
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.sim_devices.scenario import ScriptedTrajectory, WaveSegment, load_scenario
from ftbridge.sim_devices.world import CellTruth, World

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

SCENARIO = "paper"
LOOPBACK = "127.0.0.1"
CELL = "demo"
DEFAULT_OUT_DIR = Path("demo-out")
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
CONFIG_FILE = "ftbridge-demo.toml"
PLOT_FILE = "raw-vs-compensated.png"
SUMMARY_FILE = "summary.json"
#: ``--quick``: start the sim before the last four tilted poses; stop 11 s into the rotation.
QUICK_START_AT_S = 69.0
QUICK_DURATION_S = 36.0
#: The daemon begins with this payload (1 N at the sensor's origin, no offsets): a
#: calibration must hold one, and without a calibration the daemon serves no pose.
PLACEHOLDER_PAYLOAD = PayloadParams(weight_N=1.0, cog_m=np.zeros(3))

#: Time from the sim's start until the daemon streams (both start-ups).
STARTUP_ALLOWANCE_S = 3.0
#: The identification runs once the pose stream is this far past the last dwell's end,
#: so that its window is complete.
IDENTIFY_AFTER_S = 1.0
#: The shortest free rotation worth showing after the identification.
MIN_ROTATION_S = 5.0
#: A dwell window is reported once the pose stream is this far past its end.
DWELL_REPORT_LAG_S = 1.0
#: Stale-pose episodes at least this long are told apart in the summary (s).
STALE_EPISODE_MIN_S = 0.03
#: Spacing of the scenario-truth evaluations of the inertial load (s).
TRUTH_STEP_S = 0.1
CHILD_READY_TIMEOUT_S = 30.0
FIRST_DATA_TIMEOUT_S = 10.0
SERVICE_TIMEOUT_S = 5.0
CHILD_STOP_TIMEOUT_S = 15.0
SIGTERM_REPEAT_S = 1.0
#: The sim outlives the planned run by this much at most if the demo dies without
#: stopping it.
SIM_EXTRA_S = 30.0
#: The demo looks at what arrived this often; lines are printed once a second.
LIVE_INTERVAL_S = 0.2
INTERRUPTED = "ftbridge demo: interrupted; stopping the daemon and the sim"
LINE_INTERVAL_S = 1.0
#: Environment a child must not inherit: the daemon would notify the demo's service manager.
_PRIVATE_ENVIRONMENT = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


class DemoError(FtBridgeError):
    """The demo cannot start or carry on; the message says which part failed and why."""


@dataclass(frozen=True)
class DemoOptions:
    """What ``ftbridge demo`` was asked to do.

    Parameters
    ----------
    headless : bool
        Plain lines only, no live redraw (CI, tests, logs).
    duration_s : float, optional
        How long the scenario runs from the sim's start; default to the program's end.
    start_at_s : float
        Where in the scenario the sim starts (``--quick`` starts late in the
        identification).
    listen : str
        The daemon's zenoh listen endpoint (port 0: the OS chooses).
    encoding : {"protobuf", "json"}
        ``[output] encoding`` of the daemon.
    out_dir : Path
        Where the plot, ``summary.json`` and (by default) the recording go.
    record_dir : Path, optional
        Where the daemon records (MCAP); default ``out_dir``.
    seed : int
        The sim's seed.
    egm_port : int
        The UDP port the daemon's EGM receiver binds on 127.0.0.1 (0: a free one), so
        fault tests can aim at it from outside.
    """

    headless: bool = False
    duration_s: float | None = None
    start_at_s: float = 0.0
    listen: str = DEFAULT_LISTEN
    encoding: PayloadEncoding = "protobuf"
    out_dir: Path = DEFAULT_OUT_DIR
    record_dir: Path | None = None
    seed: int = 0
    egm_port: int = 0

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise ConfigError(f"--duration: expected seconds > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.start_at_s) and self.start_at_s >= 0):
            raise ConfigError(f"--start-at: expected seconds >= 0, got {self.start_at_s!r}")
        if self.encoding not in ("protobuf", "json"):
            raise ConfigError(f"--encoding: expected protobuf or json, got {self.encoding!r}")
        if re.fullmatch(r"tcp/[^:\s]+:\d+", self.listen) is None:
            raise ConfigError(f"--listen: expected tcp/HOST:PORT, got {self.listen!r}")
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"--seed: expected an integer >= 0, got {self.seed!r}")
        if not 0 <= self.egm_port < 2**16:
            raise ConfigError(f"--egm-port: expected a UDP port 0..65535, got {self.egm_port!r}")

    @property
    def recording_dir(self) -> Path:
        """The folder the daemon records into."""
        return self.record_dir if self.record_dir is not None else self.out_dir


# --- the plan: the scenario's timeline against the options ---------------------------------


@dataclass(frozen=True)
class DemoPlan:
    """When each phase happens, in seconds of the scenario's program.

    Attributes
    ----------
    world : World
        The scenario's world (its truth; its clock is not used).
    rotation_start_s : float
        End of the last dwell: the free rotation begins.
    steady_rotation_s : (float, float)
        The rotation between its ramps in and out, where the payload's inertia does not
        dominate (the summary's window).
    identify_at_s : float
        When the identification runs (the pose stream's time).
    stop_at_s : float
        When the demo stops.
    """

    world: World
    rotation_start_s: float
    steady_rotation_s: tuple[float, float]
    identify_at_s: float
    stop_at_s: float

    @property
    def truth(self) -> CellTruth:
        """The scenario's true payload and frames."""
        return self.world.truth

    @property
    def ramps_s(self) -> tuple[tuple[float, float], ...]:
        """The free rotation's ramps in and out."""
        start, end = self.steady_rotation_s
        return ((self.rotation_start_s, start), (end, end + start - self.rotation_start_s))


def plan_demo(options: DemoOptions) -> DemoPlan:
    """The phases of a run with ``options``, checked before anything starts.

    Raises
    ------
    ConfigError
        When the run would see fewer static poses than the identification needs, or
        would stop before the free rotation.
    """
    scenario = load_scenario(SCENARIO)
    world = World(scenario, seed=options.seed)
    dwells = world.dwell_windows
    end_s = world.duration_s
    trajectory = scenario.trajectory
    # the paper's program is scripted and ends in the free rotation
    assert end_s is not None
    assert isinstance(trajectory, ScriptedTrajectory)
    wave = trajectory.segments[-1]
    assert isinstance(wave, WaveSegment)
    rotation_start = dwells[-1][1]
    steady = (rotation_start + wave.ramp_s, rotation_start + wave.duration_s - wave.ramp_s)
    identify_at = rotation_start + IDENTIFY_AFTER_S
    start = options.start_at_s
    stop_at = end_s + 0.5 if options.duration_s is None else start + options.duration_s
    stop_at = min(stop_at, end_s + 0.5)
    seen = [w for w in dwells if w[0] >= start + STARTUP_ALLOWANCE_S]
    if len(seen) < MIN_POSES_JOINT:
        latest = dwells[-MIN_POSES_JOINT][0] - STARTUP_ALLOWANCE_S
        raise ConfigError(
            f"--start-at {start:g} s leaves {len(seen)} static poses before the free rotation; "
            f"the identification needs {MIN_POSES_JOINT}: start at {latest:g} s or earlier"
        )
    if stop_at < identify_at + MIN_ROTATION_S:
        shortest = identify_at + MIN_ROTATION_S - start
        raise ConfigError(
            f"--duration {options.duration_s:g} s stops before the free rotation can be shown "
            f"(the identification runs {identify_at:g} s into the scenario): "
            f"use --duration {math.ceil(shortest)} or more with --start-at {start:g}"
        )
    return DemoPlan(world, rotation_start, steady, identify_at, stop_at)


# --- the daemon's configuration ------------------------------------------------------------


def demo_config(
    *,
    netft: NetFtSection,
    tracker: TrackerSection,
    state_dir: Path,
    record_dir: Path,
    encoding: PayloadEncoding,
    egm_port: int,
) -> Config:
    """The daemon's configuration for the demo: the sim's devices, the services it uses.

    The daemon binds ``egm_port`` for the robot's EGM stream, from the sim on loopback; the
    tracker gives the pose. The filter is the default (the paper's settings).
    """
    return Config(
        cell=CellConfig(CELL),
        state=StateConfig(state_dir),
        output=OutputConfig(encoding),
        netft=netft,
        tracker=tracker,
        robot=RobotSection(host=LOOPBACK, port=egm_port, controller_host=LOOPBACK),
        record=RecordSection(dir=str(record_dir)),
        services=ServicesSection(allow_calibration_set=True),
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))  # a JSON string is a TOML basic string
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def config_toml(config: Config) -> str:
    """``config`` as the TOML file ``ftbridge run --config`` reads (every key written).

    The ``[zenoh]`` pass-through table is not written: the demo leaves it empty.
    """
    if config.zenoh:
        raise ValueError("config_toml does not write a [zenoh] table")
    lines: list[str] = []
    for section in dataclasses.fields(config):
        if section.name == "zenoh":
            continue
        table = getattr(config, section.name)
        lines.append(f"[{section.name}]")
        lines += [
            f"{f.name} = {_toml_value(getattr(table, f.name))}" for f in dataclasses.fields(table)
        ]
        lines.append("")
    return "\n".join(lines)


def initial_calibration(truth: CellTruth) -> Calibration:
    """What the daemon starts with: the scenario's mounts and :data:`PLACEHOLDER_PAYLOAD`.

    The frames come from the scenario's known mounts; identifying them through the robot
    (hand-eye) is for a later version of the demo.
    """
    return Calibration(
        PLACEHOLDER_PAYLOAD,
        A_F_S=truth.A_F_S,
        A_T_S=truth.A_T_S,
        source="ftbridge demo: the scenario's mounts, placeholder payload",
    )


# --- console -------------------------------------------------------------------------------


class Console:
    """Lines for a person: permanent lines, and one status line redrawn in place when live.

    Parameters
    ----------
    out : TextIO
    live : bool
        Redraw a status line under the permanent ones (ANSI escapes; for a terminal).
    """

    def __init__(self, out: TextIO, live: bool) -> None:
        self._out = out
        self._live = live
        self._status = ""
        self._lock = threading.Lock()

    def line(self, text: str) -> None:
        """Print ``text`` as a line of its own (thread-safe)."""
        with self._lock:
            if self._status:
                self._out.write("\r\x1b[K")
            self._out.write(text + "\n")
            if self._status:
                self._out.write(self._status)
            self._out.flush()

    def status(self, text: str) -> None:
        """Replace the live status line (ignored unless live)."""
        if not self._live:
            return
        with self._lock:
            self._status = text
            self._out.write("\r\x1b[K" + text)
            self._out.flush()

    def clear_status(self) -> None:
        """Remove the status line."""
        with self._lock:
            if self._status:
                self._out.write("\r\x1b[K")
                self._out.flush()
            self._status = ""


# --- child processes -----------------------------------------------------------------------


class ChildProcess:
    """An ``ftbridge`` command as a child process, watched through one of its streams.

    The watched stream's lines are read by a thread: those up to the one ``ready``
    accepts are handed to :meth:`wait_ready`; later ones go to ``on_line``. The other
    stream goes to a file, for the error message should the child fail.

    Parameters
    ----------
    name : str
        For messages (``"ftbridge sim"``).
    arguments : list of str
        After ``python -m ftbridge``.
    watch : {"stdout", "stderr"}
    ready : callable
        Accepts the line that says the child is ready.
    log_path : Path
        Where the other stream goes.
    on_line : callable, optional
        Receives the watched stream's lines after ready.
    """

    def __init__(
        self,
        name: str,
        arguments: list[str],
        *,
        watch: str,
        ready: Callable[[str], bool],
        log_path: Path,
        on_line: Callable[[str], None] | None = None,
    ) -> None:
        self.name = name
        self.lines: list[str] = []
        self._is_ready_line = ready
        self._on_line = on_line
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._log = log_path.open("w+", encoding="utf-8")
        environment = {k: v for k, v in os.environ.items() if k not in _PRIVATE_ENVIRONMENT}
        streams: dict[str, Any] = {"stdout": self._log, "stderr": self._log}
        streams[watch] = subprocess.PIPE
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "ftbridge", *arguments],
                stdin=subprocess.DEVNULL,
                text=True,
                env=environment,
                start_new_session=True,
                **streams,
            )
        except OSError as err:
            self._log.close()
            raise DemoError(f"cannot start {name}: {err}") from err
        watched = self.process.stdout if watch == "stdout" else self.process.stderr
        assert watched is not None
        self._reader = threading.Thread(
            target=self._read, args=(watched,), name=f"demo-{name}", daemon=True
        )
        self._reader.start()

    def _read(self, stream: IO[str]) -> None:
        ready = False
        for raw in stream:
            line = raw.rstrip("\n")
            if ready:
                if self._on_line is not None:
                    self._on_line(line)
                continue
            self._queue.put(line)
            ready = self._is_ready_line(line)
        self._queue.put(None)

    def wait_ready(
        self, stop: threading.Event, timeout_s: float = CHILD_READY_TIMEOUT_S
    ) -> list[str] | None:
        """The lines until (and with) the ready line; None when ``stop`` is set first.

        Raises
        ------
        DemoError
            When the child exits or stays silent first.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._queue.get(timeout=0.05)
            except queue.Empty:
                if stop.is_set():
                    return None
                if time.monotonic() > deadline:
                    raise DemoError(f"{self.name} did not start within {timeout_s:g} s") from None
                continue
            if line is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.process.wait(CHILD_STOP_TIMEOUT_S)
                raise DemoError(
                    f"{self.name} exited with code {self.process.returncode} before it was "
                    f"ready: {self.error_text(' | '.join(self.lines))}"
                )
            self.lines.append(line)
            if self._is_ready_line(line):
                return self.lines

    def exit_code(self) -> int | None:
        """The exit code if the child has ended, else None."""
        return self.process.poll()

    def error_text(self, fallback: str = "") -> str:
        """The end of what the child wrote to its log stream (and the watched lines)."""
        if self._log.closed:
            return fallback
        self._log.flush()
        self._log.seek(0)
        text = (self._log.read()[-1500:] + "\n" + "\n".join(self.lines[-10:])).strip()
        return text.replace("\n", " | ") or fallback or "no output"

    def close(self) -> None:
        """SIGTERM (repeated), wait, SIGKILL if it does not stop in time; idempotent.

        SIGTERM is sent again every :data:`SIGTERM_REPEAT_S`: the kernel hands a process's
        signal to any of its threads, and a Python main thread blocked in a wait without
        timeout only runs its handler once a signal reaches that thread itself.
        """
        deadline = time.monotonic() + CHILD_STOP_TIMEOUT_S
        while self.process.poll() is None and time.monotonic() < deadline:
            self.process.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(SIGTERM_REPEAT_S)
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(CHILD_STOP_TIMEOUT_S)
        self._reader.join(CHILD_STOP_TIMEOUT_S)
        for stream in (self.process.stdout, self.process.stderr):
            if stream is not None:
                stream.close()
        self._log.close()


_ORIGIN = re.compile(r"world clock starts at monotonic ([0-9.e+-]+) s")
_NETFT = re.compile(r"netft rdt udp://([\d.]+):(\d+)\s+http://[\d.]+:(\d+)\s+tcp://[\d.]+:(\d+)")
_EMSCON = re.compile(r"emscon tcp://([\d.]+):(\d+)")
_LISTENING = re.compile(r"ftbridge run: cell .* on (tcp/[^\s,;]+)")


@dataclass(frozen=True)
class SimAddresses:
    """What ``ftbridge sim`` printed: its clock origin and where the devices listen."""

    origin_s: float
    netft: NetFtSection
    tracker: TrackerSection


def parse_sim_lines(lines: list[str]) -> SimAddresses:
    """The clock origin and device addresses from ``ftbridge sim``'s first lines.

    Raises
    ------
    DemoError
        When one of them is missing.
    """
    text = "\n".join(lines)
    origin, netft, emscon = _ORIGIN.search(text), _NETFT.search(text), _EMSCON.search(text)
    if origin is None or netft is None or emscon is None:
        raise DemoError(f"ftbridge sim did not say where its devices listen: {lines}")
    host, rdt, http, tcp = netft.groups()
    return SimAddresses(
        float(origin.group(1)),
        NetFtSection(host=host, rdt_port=int(rdt), http_port=int(http), tcp_port=int(tcp)),
        TrackerSection(host=emscon.group(1), port=int(emscon.group(2))),
    )


def free_udp_port() -> int:
    """A UDP port on loopback that nothing is bound to now (the OS's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((LOOPBACK, 0))
        port: int = probe.getsockname()[1]
        return port


def sim_arguments(options: DemoOptions, run_s: float, egm_port: int) -> list[str]:
    """``ftbridge sim`` arguments: the paper scenario, OS-chosen ports but the daemon's EGM
    port, a bounded life."""
    return [
        "sim",
        "--scenario",
        SCENARIO,
        "--seed",
        str(options.seed),
        "--netft",
        "127.0.0.1:0",
        "--emscon",
        "127.0.0.1:0",
        "--egm-to",
        f"{LOOPBACK}:{egm_port}",
        "--start-at",
        repr(options.start_at_s),
        "--duration",
        f"{run_s + SIM_EXTRA_S:.1f}",
    ]


# --- what the subscriber receives ----------------------------------------------------------

#: Bits of :attr:`Series.flags`.
STALE_POSE = 1


@dataclass(frozen=True)
class Series:
    """Samples of one topic, in ``seq`` order: ``seq``, ``t_ns``, ``values`` and ``flags``."""

    seq: IntArray
    t_ns: IntArray
    values: FloatArray
    flags: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.seq.size)

    def t_s(self, origin_s: float) -> FloatArray:
        """Sample times on the scenario's clock."""
        return np.asarray(self.t_ns * 1e-9 - origin_s, dtype=np.float64)

    def where(self, keep: BoolArray) -> Series:
        """The samples where ``keep`` holds."""
        return Series(self.seq[keep], self.t_ns[keep], self.values[keep], self.flags[keep])

    @property
    def stale(self) -> BoolArray:
        """Samples the daemon computed with a stale pose."""
        return np.asarray((self.flags & STALE_POSE) != 0)


class Stream:
    """One topic's samples as flat arrays, appended by zenoh's callback threads.

    Parameters
    ----------
    width : int
        Values per sample (6 for a wrench, 7 for a pose: position and quaternion).
    """

    def __init__(self, width: int) -> None:
        self._width = width
        self._lock = threading.Lock()
        self._seq: array[int] = array("q")
        self._t_ns: array[int] = array("q")
        self._values: array[float] = array("d")
        self._flags: array[int] = array("B")
        self.decode_errors = 0

    def append(self, seq: int, t_ns: int, values: tuple[float, ...], flags: int) -> None:
        """Add one sample."""
        with self._lock:
            self._seq.append(seq)
            self._t_ns.append(t_ns)
            self._values.extend(values)
            self._flags.append(flags)

    def __len__(self) -> int:
        with self._lock:
            return len(self._seq)

    def latest(self) -> tuple[int, tuple[float, ...]] | None:
        """``t_ns`` and values of the last sample received, if any."""
        with self._lock:
            if not self._seq:
                return None
            return self._t_ns[-1], tuple(self._values[-self._width :])

    def snapshot(self, start: int = 0) -> Series:
        """Samples ``start:`` received so far, sorted by ``seq``; a repeated or
        out-of-order stamp is dropped, so ``seq`` and ``t_ns`` ascend strictly."""
        with self._lock:
            seq = np.array(self._seq[start:], dtype=np.int64)
            t_ns = np.array(self._t_ns[start:], dtype=np.int64)
            values = np.array(self._values[start * self._width :], dtype=np.float64)
            flags = np.array(self._flags[start:], dtype=np.uint8)
        order = np.argsort(seq, kind="stable")
        seq, t_ns, flags = seq[order], t_ns[order], flags[order]
        values = values.reshape(-1, self._width)[order]
        keep = np.ones(seq.size, dtype=bool)
        # keep sample k when it is later than every kept one before it, in seq and in time
        keep[1:] = (np.diff(seq) > 0) & (t_ns[1:] > np.maximum.accumulate(t_ns)[:-1])
        return Series(seq[keep], t_ns[keep], values[keep], flags[keep])


class Subscriptions:
    """The demo's zenoh subscribers to one cell's raw and compensated wrench and pose.

    Parameters
    ----------
    session : zenoh.Session
    cell : str
    encoding : {"protobuf", "json"}
    """

    def __init__(self, session: zenoh.Session, cell: str, encoding: PayloadEncoding) -> None:
        self.raw = Stream(6)
        self.compensated = Stream(6)
        self.pose = Stream(7)
        self._encoding: PayloadEncoding = encoding
        prefix = cell_prefix(cell)
        self._subscribers = [
            session.declare_subscriber(f"{prefix}/wrench/raw", self._wrench_handler(self.raw)),
            session.declare_subscriber(
                f"{prefix}/wrench/compensated", self._wrench_handler(self.compensated)
            ),
            session.declare_subscriber(f"{prefix}/pose/sensor", self._on_pose),
        ]

    def _wrench_handler(self, stream: Stream) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                w = decode(WrenchSample, sample.payload.to_bytes(), self._encoding)
            except MessageDecodeError:
                stream.decode_errors += 1
                return
            flags = STALE_POSE if Flag.POSE_STALE in w.flags else 0
            stream.append(w.seq, w.t_ns, (*w.force, *w.torque), flags)

        return on_sample

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            p = decode(SensorPose, sample.payload.to_bytes(), self._encoding)
        except MessageDecodeError:
            self.pose.decode_errors += 1
            return
        flags = STALE_POSE if Flag.POSE_STALE in p.flags else 0
        self.pose.append(p.seq, p.t_ns, (*p.position, *p.quaternion_wxyz), flags)

    @property
    def decode_errors(self) -> int:
        """Payloads that did not decode, over all topics."""
        return sum(s.decode_errors for s in (self.raw, self.compensated, self.pose))

    def close(self) -> None:
        """Undeclare the subscribers (idempotent)."""
        while self._subscribers:
            self._subscribers.pop().undeclare()  # type: ignore[no-untyped-call]


def query_json(session: zenoh.Session, key: str, request: dict[str, Any] | None) -> Any:
    """Ask a daemon service; its JSON reply.

    Raises
    ------
    DemoError
        On an error reply or none at all.
    """
    payload = json.dumps(request).encode() if request is not None else None
    for reply in session.get(key, payload=payload, timeout=SERVICE_TIMEOUT_S):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        if reply.err is not None:
            raise DemoError(f"{key} refused: {reply.err.payload.to_string()}")
    raise DemoError(f"{key}: no reply within {SERVICE_TIMEOUT_S:g} s")


def put_calibration(session: zenoh.Session, cell: str, calibration: Calibration) -> Calibration:
    """Replace the daemon's calibration with ``srv/calibration`` (its version checked)."""
    key = f"{cell_prefix(cell)}/srv/calibration"
    current = query_json(session, key, None).get("calibration")
    version = current["version"] if current else 0
    reply = query_json(session, key, {"set": calibration.content(), "expected_version": version})
    return Calibration.from_json(reply["calibration"])


# --- phase 1: identification ---------------------------------------------------------------


def tilt_from_down_deg(R_LT_S: FloatArray) -> float:
    """Angle between the sensor's Z axis and gravity: ``acos(z_S . (0, 0, -1))``."""
    return math.degrees(math.acos(max(-1.0, min(1.0, -float(R_LT_S[2, 2])))))


def identify_received(raw: Series, poses: Series, origin_s: float) -> Identification:
    """Identify the payload from what the subscriber received, as ``ftbridge identify`` would.

    ``pose/sensor`` is the sensor's pose already (the daemon applied ``tmac_to_sensor``),
    so it stands in as the tracker stream with an identity T-Mac -> sensor transform.

    Raises
    ------
    EstimationError
        Too few dwell windows, or poses that do not spread gravity's direction.
    """
    dataset = Dataset(
        ft=ForceTorqueTable(raw.t_s(origin_s), raw.values),
        tracker=PoseTable(poses.t_s(origin_s), poses.values[:, :3], poses.values[:, 3:]),
        meta=Meta(tmac_to_sensor=np.eye(4)),
    )
    return identify_dataset(dataset)


def _vector(v: FloatArray | tuple[float, ...], scale: float = 1.0, fmt: str = "8.3f") -> str:
    return " ".join(f"{x * scale:{fmt}}" for x in v)


def fit_lines(label: str, fit: PayloadFit, truth: PayloadParams) -> list[str]:
    """A payload fit beside the truth, for a person."""
    p, se = fit.payload, fit.std_errors
    return [
        f"  {label} ({fit.n_poses} poses, residual {fit.force_rms:.3f} N / "
        f"{fit.torque_rms:.4f} N*m rms):",
        f"    weight {p.weight_N:10.4f} N   +- {float(se['weight_N']):.4f}"
        f"               truth {truth.weight_N:10.4f}",
        f"    cog    {_vector(p.cog_m, 1e3)} mm  +- {_vector(se['cog_m'], 1e3, '.3f')}"
        f"  truth {_vector(truth.cog_m, 1e3)}",
        f"    F0     {_vector(p.F0_N)} N                         truth {_vector(truth.F0_N)}",
        f"    M0     {_vector(p.M0_Nm, fmt='8.4f')} N*m"
        f"                       truth {_vector(truth.M0_Nm, fmt='8.4f')}",
    ]


class DwellReporter:
    """Reports each dwell window of the pose stream once it has ended."""

    def __init__(self, console: Console, origin_s: float) -> None:
        self._console = console
        self._origin_s = origin_s
        self._reported: list[float] = []

    def update(self, raw: Stream, poses: Series) -> None:
        """Print the windows that ended since the last call, with their mean raw force."""
        if len(poses) < 100:
            return
        t = poses.t_s(self._origin_s)
        A = pose_from_xyz_quat(poses.values[:, :3], poses.values[:, 3:])
        new = [
            (start, end)
            for start, end in find_dwell_windows(t, A)
            if end < t[-1] - DWELL_REPORT_LAG_S
            and not any(abs(start - s) < 0.5 for s in self._reported)
        ]
        if not new:
            return
        wrench = raw.snapshot()
        t_raw = wrench.t_s(self._origin_s)
        for start, end in new:
            self._reported.append(start)
            R = mean_rotation(A[(t >= start) & (t <= end), :3, :3])
            force = wrench.values[(t_raw >= start) & (t_raw <= end), :3].mean(axis=0)
            self._console.line(
                f"  static pose {len(self._reported):2d} at {start:6.1f}-{end:6.1f} s: "
                f"sensor Z {tilt_from_down_deg(R):5.1f} deg from down, "
                f"raw F = ({_vector(force, fmt='8.2f')}) N"
            )


# --- phase 2: free rotation ----------------------------------------------------------------


def stale_episodes(t_s: FloatArray, stale: BoolArray) -> FloatArray:
    """``(start, end)`` times of each run of consecutive stale-pose samples, shape (K, 2)."""
    edges = np.diff(np.concatenate([[0], stale.astype(np.int8), [0]]))
    first, last = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return np.column_stack([t_s[first], t_s[last]]).reshape(-1, 2)


def after_stale(t_s: FloatArray, stale: BoolArray, *, hold_s: float, min_s: float) -> BoolArray:
    """Samples during or up to ``hold_s`` after a stale-pose episode of ``min_s`` or more.

    While the pose is stale the sensor keeps turning, so the gravity term is computed at
    an old orientation; the error grows with the episode's length and stays in the
    filtered wrench for about the filter's settling time (``hold_s``). Episodes shorter
    than ``min_s`` are left alone: their error is lost in the filter.
    """
    marked = np.zeros(t_s.size, dtype=bool)
    for start, end in stale_episodes(t_s, stale):
        if end - start >= min_s:
            marked |= (t_s >= start) & (t_s <= end + hold_s)
    return marked


def compensated_figures(compensated: Series) -> dict[str, float]:
    """RMS and maximum of the compensated force and torque norms (N, N*m)."""
    F = np.linalg.norm(compensated.values[:, :3], axis=1)
    T = np.linalg.norm(compensated.values[:, 3:], axis=1)
    # rms = sqrt(mean(|F|^2))
    return {
        "force_rms_N": float(np.sqrt(np.mean(F**2))),
        "force_max_N": float(np.max(F)),
        "torque_rms_Nm": float(np.sqrt(np.mean(T**2))),
        "torque_max_Nm": float(np.max(T)),
    }


def inertial_load_max(world: World, start_s: float, end_s: float) -> tuple[float, float]:
    """Largest inertial force and torque of the payload in ``[start_s, end_s]`` (N, N*m).

    ``load - gravity(R)`` from the scenario's truth, every :data:`TRUTH_STEP_S`: what the
    motion adds to the weight, and gravity compensation does not remove.
    """
    payload = world.truth.payload
    times = np.arange(start_s, end_s + 0.5 * TRUTH_STEP_S, TRUTH_STEP_S)
    inertial = np.array(
        [
            world.true_load_wrench(t) - gravity_wrench(payload, world.true_sensor_pose(t)[:3, :3])
            for t in times
        ]
    ).reshape(-1, 6)
    if not len(inertial):
        return 0.0, 0.0
    return (
        float(np.max(np.linalg.norm(inertial[:, :3], axis=1))),
        float(np.max(np.linalg.norm(inertial[:, 3:], axis=1))),
    )


@dataclass
class RawSwing:
    """The range of each raw force component over the free rotation so far."""

    low: FloatArray = field(default_factory=lambda: np.full(3, np.inf))
    high: FloatArray = field(default_factory=lambda: np.full(3, -np.inf))

    def add(self, force: FloatArray) -> None:
        """Extend the range with samples ``(N, 3)``."""
        if len(force):
            self.low = np.minimum(self.low, force.min(axis=0))
            self.high = np.maximum(self.high, force.max(axis=0))

    @property
    def largest(self) -> float:
        """The largest ``max - min`` of the three components (N)."""
        return float(np.max(self.high - self.low)) if np.all(np.isfinite(self.low)) else 0.0


# --- the run -------------------------------------------------------------------------------


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` while inside (main thread only; restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class _Story:
    """The phases of one run, told from what the subscriber receives."""

    def __init__(
        self,
        options: DemoOptions,
        plan: DemoPlan,
        console: Console,
        session: zenoh.Session,
        streams: Subscriptions,
        origin_s: float,
    ) -> None:
        self.options = options
        self.plan = plan
        self.console = console
        self.session = session
        self.streams = streams
        self.origin_s = origin_s
        self.identification: Identification | None = None
        self.calibration: Calibration | None = None
        self.calibrated_ns: int | None = None
        self.status: dict[str, Any] | None = None
        self.settle_s = filter_characteristics(Config().filter.kalman_params()).settling_time_s
        self._dwells = DwellReporter(console, origin_s)
        self._swing = RawSwing()
        self._raw_cursor = 0
        self._comp_cursor = 0
        self._next_line_s = 0.0

    def now_s(self) -> float:
        """The scenario's time now."""
        return time.monotonic() - self.origin_s

    def tick(self) -> None:
        """One look at what arrived: identify, report dwells, or print the rotation's line.

        Called every :data:`LIVE_INTERVAL_S`; what prints lines does so once a second.
        """
        now = self.now_s()
        if self.identification is not None:
            if now >= self._next_line_s:
                self._next_line_s = now + LINE_INTERVAL_S
                self._rotation_line(now)
            return
        pose = self.streams.pose.latest()
        if pose is not None and pose[0] * 1e-9 - self.origin_s >= self.plan.identify_at_s:
            self._identify(self.streams.pose.snapshot())
            return
        if now >= self._next_line_s:
            self._next_line_s = now + LINE_INTERVAL_S
            self._dwells.update(self.streams.raw, self.streams.pose.snapshot())
        raw = self.streams.raw.latest()
        force = "no wrench yet" if raw is None else f"raw F = ({_vector(raw[1][:3], fmt='7.1f')}) N"
        self.console.status(
            f"  t = {now:6.1f} s  identification motion until "
            f"{self.plan.rotation_start_s:g} s   {force}"
        )

    def _identify(self, poses: Series) -> None:
        result = identify_received(self.streams.raw.snapshot(), poses, self.origin_s)
        truth = self.plan.truth.payload
        self.console.clear_status()
        self.console.line(
            f"identification from the {len(result.poses)} static poses received "
            "(pose/sensor and wrench/raw):"
        )
        for text in fit_lines("joint least squares", result.joint, truth):
            self.console.line(text)
        if result.paper is not None:
            for text in fit_lines("the paper's procedure (flip + Eq. 19)", result.paper, truth):
                self.console.line(text)
        else:
            self.console.line(
                f"  the paper's procedure: not with these poses: {result.paper_unavailable}"
            )
        self.console.line(
            "  frames: tmac_to_sensor and flange_to_sensor are the scenario's mounts "
            "(identifying them through the robot, hand-eye, is for a later version)"
        )
        calibration = Calibration(
            result.joint.payload,
            A_F_S=self.plan.truth.A_F_S,
            A_T_S=self.plan.truth.A_T_S,
            source=f"ftbridge demo: joint identification from {result.joint.n_poses} poses",
        )
        stored = put_calibration(self.session, CELL, calibration)
        self.calibrated_ns = time.monotonic_ns()
        self.identification, self.calibration = result, stored
        self.console.line(
            f"calibration {stored.id} (version {stored.version}) in use through "
            f"srv/calibration at {self.now_s():.1f} s"
        )
        self.console.line(
            f"phase 2: free rotation from {self.plan.rotation_start_s:g} s, like the paper's "
            "Fig. 7: the raw force swings with the payload's weight, the compensated stays "
            "near zero"
        )
        self._raw_cursor = len(self.streams.raw)
        self._comp_cursor = len(self.streams.compensated)
        self._next_line_s = self.now_s() + LINE_INTERVAL_S

    def _rotation_line(self, now: float) -> None:
        raw = self.streams.raw.snapshot(self._raw_cursor)
        comp = self.streams.compensated.snapshot(self._comp_cursor)
        self._raw_cursor += len(raw)
        self._comp_cursor += len(comp)
        self._swing.add(raw.values[raw.t_s(self.origin_s) >= self.plan.rotation_start_s, :3])
        if not len(raw) or not len(comp):
            self.console.line(f"  t = {now:6.1f} s  no samples in the last second")
            return
        F = np.linalg.norm(comp.values[:, :3], axis=1)
        T = np.linalg.norm(comp.values[:, 3:], axis=1)
        stale = int(np.count_nonzero(comp.stale))
        t = comp.t_s(self.origin_s)
        inertial_N, _ = inertial_load_max(self.plan.world, float(t[0]), float(t[-1]))
        self.console.line(
            f"  t = {now:6.1f} s  raw F = ({_vector(raw.values[-1, :3], fmt='7.1f')}) N, "
            f"swing so far {self._swing.largest:5.1f} N   compensated |F| max "
            f"{float(F.max()):.3f} N, |T| max {float(T.max()):.4f} N*m   "
            f"(inertial load {inertial_N:.3f} N)"
            + (f"   {stale} samples with a stale pose" if stale else "")
        )

    def fetch_status(self) -> None:
        """Keep the daemon's status (streams and counters) for the summary."""
        try:
            self.status = query_json(self.session, f"{cell_prefix(CELL)}/srv/status", None)
        except DemoError as err:
            self.console.line(f"no status from the daemon: {err}")

    def summary(self) -> dict[str, Any]:
        """The end of the run: figures printed, and returned for ``summary.json``."""
        if self.identification is None or self.calibrated_ns is None:
            raise DemoError(
                "the run ended before the identification: no sensor pose reached "
                f"{self.plan.identify_at_s:g} s into the scenario"
            )
        raw = self.streams.raw.snapshot()
        comp = self.streams.compensated.snapshot()
        rotation_start = self.plan.rotation_start_s
        t_raw = raw.t_s(self.origin_s)
        swing = np.ptp(raw.values[t_raw >= rotation_start, :3], axis=0)
        settled_s = self.calibrated_ns * 1e-9 - self.origin_s + self.settle_s
        start_s = max(self.plan.steady_rotation_s[0], settled_s)
        end_s = self.plan.steady_rotation_s[1]
        t_comp = comp.t_s(self.origin_s)
        steady = comp.where((t_comp >= start_s) & (t_comp <= end_s))
        if len(steady) == 0:
            raise DemoError("no compensated samples of the free rotation arrived")
        t = steady.t_s(self.origin_s)
        all_figures = compensated_figures(steady)
        affected = after_stale(t, steady.stale, hold_s=self.settle_s, min_s=STALE_EPISODE_MIN_S)
        fresh = steady.where(~affected)
        fresh_figures = compensated_figures(fresh) if len(fresh) else None
        inertial_N, inertial_Nm = inertial_load_max(self.plan.world, float(t[0]), float(t[-1]))
        truth = self.plan.truth.payload
        self.console.line(
            f"free rotation {t[0]:.1f}-{t[-1]:.1f} s: between the motion's ramps in and out, "
            f"and from {self.settle_s:.1f} s (the filter's settling time) after the calibration:"
        )
        self.console.line(
            f"  raw force swing (max - min)  Fx {swing[0]:6.1f}  Fy {swing[1]:6.1f}  "
            f"Fz {swing[2]:6.1f} N   (payload weight {truth.weight_N:.3f} N)"
        )
        self.console.line(_figures_line("compensated, all samples  ", all_figures))
        if int(np.count_nonzero(affected)):
            episodes = stale_episodes(t, steady.stale)
            long = int(np.count_nonzero(np.diff(episodes, axis=1) >= STALE_EPISODE_MIN_S))
            self.console.line(
                f"  {int(np.count_nonzero(steady.stale))} samples had a stale pose (tracker "
                f"gaps beyond the sync's limit: a busy machine), {long} episodes of "
                f"{STALE_EPISODE_MIN_S * 1e3:.0f} ms or more; without them and the "
                f"{self.settle_s:.1f} s after each:"
            )
            if fresh_figures is not None:
                self.console.line(_figures_line("compensated, fresh poses  ", fresh_figures))
        self.console.line(
            f"  for scale: the payload's inertial load in this motion (scenario truth; gravity "
            f"compensation leaves it in) reaches {inertial_N:.3f} N and {inertial_Nm:.4f} N*m"
        )
        self._stream_lines()
        identification = self.identification
        return {
            "scenario": SCENARIO,
            "seed": self.options.seed,
            "start_at_s": self.options.start_at_s,
            "identification": {
                "static_poses": len(identification.poses),
                "windows_s": np.stack(
                    [identification.poses.t_start, identification.poses.t_end], axis=1
                ).tolist(),
                "joint": identification.joint.to_dict(),
                "paper": identification.paper.to_dict() if identification.paper else None,
                "truth": truth.to_dict(),
            },
            "calibration_id": self.calibration.id if self.calibration else None,
            "rotation": {
                "window_s": [float(t[0]), float(t[-1])],
                "samples": len(steady),
                "raw_force_swing_N": swing.tolist(),
                **all_figures,
                "stale_pose_samples": int(np.count_nonzero(steady.stale)),
                "fresh": (
                    {"samples": len(fresh), **fresh_figures} if fresh_figures is not None else None
                ),
                "inertial_load_max_N": inertial_N,
                "inertial_load_max_Nm": inertial_Nm,
            },
            "received": {
                "raw": len(raw),
                "compensated": len(comp),
                "pose": len(self.streams.pose),
                "decode_errors": self.streams.decode_errors,
            },
            "daemon_status": self.status,
        }

    def _stream_lines(self) -> None:
        streams = (self.status or {}).get("streams", [])
        parts = [
            f"{s['name']} {s['received']} received, {s['gaps']} gaps, {s['reconnects']} reconnects"
            for s in streams
            if s.get("name") != "pipeline"
        ]
        if parts:
            self.console.line("  daemon inputs: " + "; ".join(parts))

    def plot(self, path: Path) -> Path:
        """Raw against compensated wrench of the whole run (compensated once calibrated)."""
        assert self.calibrated_ns is not None
        assert self.identification is not None
        raw = self.streams.raw.snapshot()
        comp = self.streams.compensated.snapshot()
        comp = comp.where(comp.t_ns >= self.calibrated_ns)
        poses = self.identification.poses
        fit = self.identification.joint
        calibrated_s = self.calibrated_ns * 1e-9 - self.origin_s
        return plot_raw_vs_compensated(
            path,
            WrenchTrace(raw.t_s(self.origin_s), raw.values[:, :3], raw.values[:, 3:]),
            WrenchTrace(comp.t_s(self.origin_s), comp.values[:, :3], comp.values[:, 3:]),
            dwell_windows_s=list(zip(poses.t_start.tolist(), poses.t_end.tolist(), strict=True)),
            calibrated_at_s=calibrated_s,
            settled_at_s=calibrated_s + self.settle_s,
            rotation_start_s=self.plan.rotation_start_s,
            ramps_s=self.plan.ramps_s,
            title=(
                f"ftbridge demo, scenario '{SCENARIO}': {fit.payload.weight_N:.3f} N identified "
                f"from {fit.n_poses} static poses (truth {self.plan.truth.payload.weight_N:g} N), "
                "then free rotation"
            ),
        )


def _figures_line(label: str, figures: dict[str, float]) -> str:
    return (
        f"  {label} |F| rms {figures['force_rms_N']:.3f} N, max {figures['force_max_N']:.3f} N;"
        f"  |T| rms {figures['torque_rms_Nm']:.4f} N*m, max {figures['torque_max_Nm']:.4f} N*m"
    )


def _recordings(directory: Path) -> set[Path]:
    return set(directory.glob("*.mcap")) if directory.is_dir() else set()


def run_demo(options: DemoOptions, *, out: TextIO) -> int:
    """Run the virtual cell and the daemon together and tell the paper's story.

    Parameters
    ----------
    options : DemoOptions
    out : TextIO
        Where the demo's lines go (a terminal gets a live status line unless headless).

    Returns
    -------
    int
        0 when the run completed, 130 when SIGINT or SIGTERM stopped it.

    Raises
    ------
    ConfigError
        For options the run cannot honour (checked before anything starts).
    DemoError, EstimationError
        When a part fails to start or stops, or the data do not allow the identification.
    """
    plan = plan_demo(options)
    console = Console(out, live=not options.headless and out.isatty())
    stop = threading.Event()
    record_dir = options.recording_dir
    recordings_before = _recordings(record_dir)
    console.line(
        f"ftbridge demo: the cell of Xue et al. 2024, simulated (scenario '{SCENARIO}', seed "
        f"{options.seed}), from {options.start_at_s:g} s to {plan.stop_at_s:g} s of its program"
    )
    with (
        _stop_on_signals(stop),
        tempfile.TemporaryDirectory(prefix="ftbridge-demo-") as tmp,
        contextlib.ExitStack() as stack,
    ):
        started = _start_children(options, plan, Path(tmp), console, stack, stop)
        if started is None:
            console.line(INTERRUPTED)
            return 130
        children, origin_s, endpoint = started
        session = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
        stack.callback(session.close)
        streams = Subscriptions(session, CELL, options.encoding)
        stack.callback(streams.close)
        story = _Story(options, plan, console, session, streams, origin_s)
        if not _wait_for_data(streams, children, stop):
            console.line(INTERRUPTED)
            return 130
        console.line(
            f"phase 1: identification motion until {plan.rotation_start_s:g} s -- the zero point "
            "at Z-down, the flip, tilted poses; the daemon compensates a placeholder payload "
            "until the identification"
        )
        while not stop.is_set() and story.now_s() < plan.stop_at_s:
            _check_running(children)
            story.tick()
            stop.wait(LIVE_INTERVAL_S)
        console.clear_status()
        if stop.is_set():
            console.line(INTERRUPTED)
            return 130
        story.fetch_status()
        stack.close()  # subscriber, daemon (which finishes the recording), sim
        summary = story.summary()
    recordings = sorted(_recordings(record_dir) - recordings_before)
    summary["recording"] = [str(p) for p in recordings]
    for path in recordings:
        console.line(f"recording: {path} ({path.stat().st_size / 1e6:.1f} MB)")
    try:
        plot = story.plot(options.out_dir / PLOT_FILE)
        summary["plot"] = str(plot)
        console.line(f"plot: {plot}")
    except PlotError as err:
        console.line(f"no plot: {err}")
    summary_path = options.out_dir / SUMMARY_FILE
    write_json_atomically(summary_path, summary)
    console.line(f"summary: {summary_path}")
    return 0


def _start_children(
    options: DemoOptions,
    plan: DemoPlan,
    folder: Path,
    console: Console,
    stack: contextlib.ExitStack,
    stop: threading.Event,
) -> tuple[tuple[ChildProcess, ChildProcess], float, str] | None:
    """Start the sim, then the daemon on its devices; both are closed by ``stack``.

    Returns
    -------
    tuple or None
        The children, the scenario clock's origin and the daemon's zenoh endpoint; None
        when ``stop`` was set meanwhile.
    """
    egm_port = options.egm_port or free_udp_port()
    sim = ChildProcess(
        "ftbridge sim",
        sim_arguments(options, plan.stop_at_s - options.start_at_s, egm_port),
        watch="stdout",
        ready=lambda line: line == "ready",
        log_path=folder / "sim.log",
    )
    stack.callback(sim.close)
    announced = sim.wait_ready(stop)
    if announced is None:
        return None
    where = parse_sim_lines(announced)
    console.line(
        f"  ftbridge sim (pid {sim.process.pid}): netft udp://{where.netft.host}:"
        f"{where.netft.rdt_port}, tracker tcp://{where.tracker.host}:{where.tracker.port}"
    )
    state_dir = folder / "state"
    CalibrationStore(state_dir).replace(initial_calibration(plan.truth), expected_version=0)
    config = demo_config(
        netft=where.netft,
        tracker=where.tracker,
        state_dir=state_dir,
        record_dir=options.recording_dir.resolve(),
        encoding=options.encoding,
        egm_port=egm_port,
    )
    config_path = state_dir / CONFIG_FILE
    config_path.write_text(config_toml(config), encoding="utf-8")
    daemon = ChildProcess(
        "ftbridge run",
        ["run", "--config", str(config_path), "--listen", options.listen],
        watch="stderr",
        ready=lambda line: _LISTENING.search(line) is not None,
        log_path=folder / "run.log",
        on_line=lambda line: console.line(f"  {line}"),
    )
    stack.callback(daemon.close)
    lines = daemon.wait_ready(stop)
    if lines is None:
        return None
    for line in lines:
        console.line(f"  {line}")
    listening = _LISTENING.search(lines[-1])
    assert listening is not None
    console.line(
        f"  ftbridge run (pid {daemon.process.pid}) on a configuration built in code: robot "
        f"(EGM) into udp://{LOOPBACK}:{egm_port}, the tracker gives the pose; "
        f"{options.encoding} payloads; recording to "
        f"{options.recording_dir}"
    )
    return (sim, daemon), where.origin_s, listening.group(1)


def _check_running(children: tuple[ChildProcess, ...]) -> None:
    for child in children:
        code = child.exit_code()
        if code is not None:
            raise DemoError(f"{child.name} exited with code {code}: {child.error_text()}")


def _wait_for_data(
    streams: Subscriptions, children: tuple[ChildProcess, ...], stop: threading.Event
) -> bool:
    """Wait for the first wrench and pose; False when stopped first."""
    deadline = time.monotonic() + FIRST_DATA_TIMEOUT_S
    while not (len(streams.raw) and len(streams.pose)):
        _check_running(children)
        if time.monotonic() > deadline:
            raise DemoError(
                f"no wrench and pose from the daemon within {FIRST_DATA_TIMEOUT_S:g} s "
                f"(received {len(streams.raw)} wrenches, {len(streams.pose)} poses)"
            )
        if stop.wait(0.05):
            return False
    return True
