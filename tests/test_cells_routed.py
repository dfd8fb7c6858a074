"""A plant of three cells behind one zenoh router: every daemon reaches the others and the
viewers only through the router, and the router's access control keeps each cell's services
to its own operators.

Three virtual cells (``ftbridge sim`` + ``ftbridge run`` each, in their own processes); the
router is a router-mode session of this process configured from the shipped
``systemd/zenoh-router-cells.json5`` (only its endpoint and credentials file replaced),
listening on an ephemeral loopback port read back from its admin space. The daemons are
zenoh clients of the router: clients link to their router only, so no daemon can reach
another directly. (Peers would not do here: zenoh 1.10's router does not forward between
two peers, which it expects to mesh between themselves -- with scouting off they never do,
and no sample crossed; docs/plant.md.) Sensors run at 250 Hz to keep six real-time
processes light on a shared 2-core machine; nothing here depends on the rate.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import signal
import subprocess
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import zenoh
from sim_process import FTBRIDGE, SimLauncher, SimProcess, daemon_config

from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.wire.topics import SERVICE_STATUS, service_key
from ftbridge.errors import ConfigError

pytestmark = [pytest.mark.multiprocess, pytest.mark.flaky(reruns=2, reruns_delay=2)]

ROUTER_CONFIG = Path(__file__).resolve().parents[1] / "systemd" / "zenoh-router-cells.json5"
CELLS = ("cell1", "cell2", "cell3")
RATE_HZ = 250
#: Every account of the test's credentials file (the file's format: ``user:password``).
PASSWORDS = {
    **{f"ftbridge-{cell}": f"daemon-secret-{cell}" for cell in CELLS},
    **{f"operator-{cell}": f"operator-secret-{cell}" for cell in CELLS},
    "viewer": "viewer-secret",
}


def open_router(tmp_path: Path) -> tuple[zenoh.Session, str]:
    """The shipped router configuration on ``tcp/127.0.0.1:0``; the session and its endpoint."""
    credentials = tmp_path / "credentials.txt"
    credentials.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    overrides = {
        "listen/endpoints": ["tcp/127.0.0.1:0"],
        "transport/auth/usrpwd/dictionary_file": str(credentials),
        # The OS chose the port: read it back from the admin space (read-only).
        "adminspace/enabled": True,
        "adminspace/permissions/read": True,
        "adminspace/permissions/write": False,
    }
    for path, value in overrides.items():
        config.insert_json5(path, json.dumps(value))
    router = zenoh.open(config)
    (endpoint,) = listen_locators(router)
    return router, endpoint


def client(endpoint: str, user: str, password: str | None = None) -> zenoh.Session:
    """A client session of the router, logged in as ``user``."""
    auth = {"user": user, "password": PASSWORDS[user] if password is None else password}
    return open_session(
        {
            "mode": "client",
            "connect": {"endpoints": [endpoint], "timeout_ms": 3000},
            "listen": {"endpoints": []},
            "transport": {"auth": {"usrpwd": auth}},
        }
    )


def zenoh_toml(endpoint: str, cell: str) -> str:
    """The daemon's ``[zenoh]``: a client of the router, logged in as its cell."""
    user = f"ftbridge-{cell}"
    return (
        f'[zenoh]\nmode = "client"\n'
        f'[zenoh.connect]\nendpoints = ["{endpoint}"]\n'
        f"[zenoh.listen]\nendpoints = []\n"
        f'[zenoh.transport.auth.usrpwd]\nuser = "{user}"\npassword = "{PASSWORDS[user]}"\n'
    )


class Daemon:
    """``ftbridge run`` of one cell, its log in a file (read until it says it runs)."""

    def __init__(self, config: Path, log: Path) -> None:
        self.config, self.log_path = config, log
        self.process = self._start()

    def _start(self) -> subprocess.Popen[bytes]:
        with self.log_path.open("ab") as log:
            process = subprocess.Popen([FTBRIDGE, "run", "--config", str(self.config)], stderr=log)
        deadline = time.monotonic() + 30
        while "ftbridge run: cell" not in self.log_path.read_text():
            assert process.poll() is None, self.log_path.read_text()
            assert time.monotonic() < deadline, self.log_path.read_text()
            time.sleep(0.05)
        return process

    def stop(self) -> None:
        self.process.send_signal(signal.SIGTERM)
        assert self.process.wait(timeout=30) == 0, self.log_path.read_text()

    def restart(self) -> None:
        self.stop()
        self.log_path.write_text("")
        self.process = self._start()


class Seen:
    """What the viewer's subscriber received: each cell's sample sequence numbers."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.seqs: dict[str, list[int]] = defaultdict(list)

    def __call__(self, sample: zenoh.Sample) -> None:
        cell = str(sample.key_expr).split("/")[1]
        seq = json.loads(sample.payload.to_bytes())["seq"]
        with self._lock:
            self.seqs[cell].append(seq)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {cell: len(seqs) for cell, seqs in self.seqs.items()}

    def snapshot(self) -> dict[str, list[int]]:
        with self._lock:
            return {cell: list(seqs) for cell, seqs in self.seqs.items()}


def wait_for(condition: Callable[[], bool], timeout_s: float = 60.0) -> None:
    """Poll until ``condition`` holds (a state reached, never a rate)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def contiguous(seqs: list[int]) -> bool:
    """Every number from the first to the last, once each, in order."""
    return seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def breaks(seqs: list[int]) -> list[tuple[int, int]]:
    """Where ``seqs`` is not contiguous: (number before, number after) of each break."""
    return [(a, b) for a, b in itertools.pairwise(seqs) if b != a + 1]


def restart_run(seqs: list[int], start: int) -> list[int]:
    """The samples from where the sequence begins again (a new daemon) after ``start``."""
    for i in range(max(start, 1), len(seqs)):
        if seqs[i] < seqs[i - 1]:
            return seqs[i:]
    return []


def replies(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> list[dict[str, Any]]:
    """The documents of the OK replies to a query (none when the router drops it)."""
    return [
        json.loads(r.ok.payload.to_bytes())
        for r in session.get(key, timeout=timeout_s)
        if r.ok is not None
    ]


@pytest.fixture
def plant(tmp_path: Path) -> Iterator[tuple[str, dict[str, Daemon]]]:
    router, endpoint = open_router(tmp_path)
    launcher = SimLauncher()
    daemons: dict[str, Daemon] = {}
    try:
        # The cells start side by side: each start is mostly its own interpreter's imports.
        with ThreadPoolExecutor(len(CELLS)) as pool:
            sims = list(
                pool.map(
                    lambda seed: launcher.start(
                        "--start-at", "96", "--netft-rate", str(RATE_HZ), seed=seed
                    ),
                    range(1, len(CELLS) + 1),
                )
            )

            def start_daemon(cell: str, sim: SimProcess) -> Daemon:
                directory = tmp_path / cell
                directory.mkdir()
                extra = f"[filter]\nrate_hz = {RATE_HZ}\n" + zenoh_toml(endpoint, cell)
                config = daemon_config(directory, sim, cell=cell, extra=extra)
                return Daemon(config, directory / "daemon.log")

            daemons.update(zip(CELLS, pool.map(start_daemon, CELLS, sims), strict=True))
        yield endpoint, daemons
    finally:
        for daemon in daemons.values():
            if daemon.process.poll() is None:
                daemon.stop()
        launcher.close()
        router.close()  # type: ignore[no-untyped-call]


@pytest.mark.timeout(240)
def test_three_cells_through_one_router_restart_and_access_control(
    plant: tuple[str, dict[str, Daemon]],
) -> None:
    endpoint, daemons = plant
    with contextlib.ExitStack() as stack:
        viewer = client(endpoint, "viewer")
        stack.callback(viewer.close)
        seen = Seen()
        stack.callback(viewer.declare_subscriber("ftbridge/*/wrench/compensated", seen).undeclare)

        # Every cell reaches the viewer through the router.
        wait_for(lambda: all(seen.counts().get(cell, 0) > RATE_HZ for cell in CELLS))
        before = seen.snapshot()

        # cell2's daemon restarts; the others stream on.
        daemons["cell2"].restart()
        stopped_at = len(before["cell2"])
        wait_for(lambda: len(restart_run(seen.snapshot()["cell2"], stopped_at)) > RATE_HZ)
        after = seen.snapshot()

        # Services: each cell's operators reach their cell only; a viewer none.
        operators = {}
        for cell in ("cell1", "cell2"):
            operators[cell] = client(endpoint, f"operator-{cell}")
            stack.callback(operators[cell].close)
        asked = {
            (who, cell): replies(session, service_key(cell, SERVICE_STATUS))
            for who, session in (*operators.items(), ("viewer", viewer))
            for cell in ("cell1", "cell2")
        }
        wide = replies(operators["cell1"], "ftbridge/*/srv/status")
    with pytest.raises(ConfigError, match="cannot open a session"):
        client(endpoint, "viewer", password="wrong").close()  # type: ignore[no-untyped-call]

    # Cells 1 and 3 never noticed: one unbroken run of samples across cell2's restart.
    for cell in ("cell1", "cell3"):
        window = after[cell][len(before[cell]) - RATE_HZ :]
        assert len(window) > 2 * RATE_HZ
        assert contiguous(window), (cell, breaks(window))
    # cell2: unbroken before it stopped, and again from its restart (numbering anew).
    restarted = restart_run(after["cell2"], stopped_at)
    assert contiguous(restarted), breaks(restarted)
    stopped = after["cell2"][: len(after["cell2"]) - len(restarted)][-RATE_HZ:]
    assert contiguous(stopped), breaks(stopped)

    for (who, cell), documents in asked.items():
        if who == cell:  # the cell's status document (its state may be anything)
            assert len(documents) == 1, (who, cell)
            assert "streams" in documents[0], (who, cell)
        else:
            assert documents == [], (who, cell)
    assert wide == []  # a wider key than the operator's own cell is not let through
