"""The tool library: named payloads stored beside the calibration, switched by ``srv/tool``.

The store is checked on its own (persistence across a new instance -- what a restart
sees --, versions, refusals); the switch end to end with ``ftbridge sim``, ``ftbridge run``
and zenoh sessions on loopback: the status names the tool, every compensated sample names
the tool it was compensated for, the samples after a switch are flagged settling, an
unknown name is refused, and a restart keeps the tool last selected.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_process import SimLauncher, SimProcess, daemon_config
from test_daemon_e2e import Daemon, query, query_status

from ftbridge.daemon.calibration import Calibration, CalibrationError, CalibrationStore
from ftbridge.daemon.tools import Tool, ToolLibrary, UnknownToolError, with_tool
from ftbridge.estimator.payload import PayloadParams


def payload(weight_N: float, cog_z_m: float = 0.05) -> PayloadParams:
    return PayloadParams(weight_N, np.array([0.0, 0.0, cog_z_m]), np.ones(3), np.zeros(3))


def test_the_library_persists_across_instances_and_counts_versions(tmp_path: Path) -> None:
    library = ToolLibrary(tmp_path)
    assert library.load().version == 0
    library.store(Tool("gripper", payload(40.0), (0.1, 0.1, 0.2, 0.0, 0.0, 0.0)))
    library.store(Tool("probe", payload(5.0)), expected_version=1)
    again = ToolLibrary(tmp_path).load()  # what a restarted daemon reads
    assert again.version == 2
    assert sorted(again.tools) == ["gripper", "probe"]
    assert again.get("gripper").payload.weight_N == 40.0
    assert again.get("gripper").inertia_kgm2 == (0.1, 0.1, 0.2, 0.0, 0.0, 0.0)
    assert again.get("probe").inertia_kgm2 is None
    assert again.get("probe").created_utc  # stamped when stored
    with pytest.raises(CalibrationError, match="changed meanwhile"):
        library.store(Tool("probe", payload(6.0)), expected_version=1)


def test_an_unknown_tool_is_refused_naming_the_known_ones(tmp_path: Path) -> None:
    library = ToolLibrary(tmp_path)
    library.store(Tool("gripper", payload(40.0)))
    with pytest.raises(UnknownToolError, match=r"unknown tool 'drill'.*gripper"):
        library.load().get("drill")


@pytest.mark.parametrize(
    "text",
    [
        "not json",
        '{"format": 2, "version": 1, "tools": {}}',
        '{"format": 1, "version": 1, "tools": {"g": {"payload": {"weight_N": -1, "cog_m": [0,0,0]}}}}',
        '{"format": 1, "version": 1, "tools": {"g": {"payload": {"weight_N": 1, "cog_m": [0,0,0]},'
        ' "inertia_kgm2": [1, 2]}}}',
    ],
)
def test_a_damaged_library_is_refused(tmp_path: Path, text: str) -> None:
    (tmp_path / "tools.json").write_text(text)
    with pytest.raises(CalibrationError, match="tools.json"):
        ToolLibrary(tmp_path).load()


def test_a_named_tool_changes_the_calibration_id_and_an_unnamed_one_keeps_old_ids(
    tmp_path: Path,
) -> None:
    store = CalibrationStore(tmp_path)
    base = store.replace(Calibration(payload(40.0), np.eye(4)), expected_version=0)
    doc = json.loads(store.path.read_text())
    assert "tool" not in doc  # files without a tool stay as they were, ids included
    switched = store.replace(
        with_tool(base, Tool("probe", payload(5.0)), "test"), expected_version=1
    )
    loaded = store.load()
    assert loaded is not None
    assert loaded.tool == "probe"
    assert loaded.payload.weight_N == 5.0
    assert loaded.id == switched.id != base.id
    np.testing.assert_array_equal(loaded.A_F_S, base.A_F_S)  # the cell's frames are kept


# --- end to end ---------------------------------------------------------------------------


@pytest.fixture
def start_sim() -> Iterator[Callable[..., SimProcess]]:
    launcher = SimLauncher()
    yield launcher.start
    launcher.close()


class Compensated:
    """A zenoh subscriber of this process on ``wrench/compensated`` (JSON)."""

    def __init__(self, endpoint: str) -> None:
        from ftbridge.daemon.zenoh_session import open_session

        self.samples: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._session = open_session(
            {"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}}
        )
        self._sub = self._session.declare_subscriber(
            "ftbridge/e2e/wrench/compensated", self._on_sample
        )

    def _on_sample(self, sample: Any) -> None:
        with self._lock:
            self.samples.append(json.loads(sample.payload.to_bytes()))

    def wait_for(self, count: int, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.samples) >= count:
                    return
            time.sleep(0.05)
        raise AssertionError(f"{len(self.samples)} compensated samples, wanted {count}")

    def close(self) -> list[dict[str, Any]]:
        self._sub.undeclare()  # type: ignore[no-untyped-call]
        self._session.close()  # type: ignore[no-untyped-call]
        with self._lock:
            return list(self.samples)


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_a_tool_switch_is_visible_flagged_refused_when_unknown_and_kept_over_a_restart(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    sim = start_sim()
    truth = sim.world.truth
    extra = '[services]\nallow_tool = true\n[tool]\nname = "truth"\n'
    config = daemon_config(tmp_path, sim, cell="e2e", extra=extra)
    library = ToolLibrary(tmp_path / "state")
    library.store(Tool("truth", truth.payload, source="scenario"))
    heavier = replace(truth.payload, weight_N=truth.payload.weight_N + 20.0)
    library.store(Tool("heavier", heavier, source="test"))

    daemon = Daemon(config)
    try:
        before = query_status(daemon.endpoint)
        assert before["tool"] == "truth"
        compensated = Compensated(daemon.endpoint)
        try:
            compensated.wait_for(300)
            with pytest.raises(AssertionError, match="unknown tool 'drill'.*heavier, truth"):
                query(daemon.endpoint, "tool", {"select": "drill"})
            reply = query(daemon.endpoint, "tool", {"select": "heavier"})
            switched_at = len(compensated.samples)
            compensated.wait_for(switched_at + 1500)
        finally:
            samples = compensated.close()
        after = query_status(daemon.endpoint)
        listing = query(daemon.endpoint, "tool")
    finally:
        daemon.stop()

    assert reply["active"] == "heavier"
    assert after["tool"] == "heavier" == listing["active"]
    assert after["calibration_id"] == reply["calibration"]["id"] != before["calibration_id"]
    assert sorted(listing["tools"]) == ["heavier", "truth"]
    # Every sample names one tool; the switch happens once, at one sample.
    tools = [s["tool"] for s in samples]
    assert set(tools) == {"truth", "heavier"}
    first = tools.index("heavier")
    assert all(t == "truth" for t in tools[:first]) and all(t == "heavier" for t in tools[first:])
    # The filter restarts at the switch: the first samples of the new tool are flagged
    # settling (its settling time, 1 s of samples with the paper's filter, is flagged whole).
    settling = ["filter_settling" in s["flags"] for s in samples[first:]]
    assert all(settling[:200])
    assert not all(settling)  # and the flag ends
    # Unflagged samples of the new tool: compensated with the heavier payload, the force
    # along gravity is off by the 20 N the payload says more -- one tool's payload, no mix.
    clean = [s for s in samples[first:] if not s["flags"]]
    assert clean
    magnitudes = [float(np.linalg.norm(s["force"])) for s in clean]
    assert min(magnitudes) > 18.0 and max(magnitudes) < 22.0

    # A restart without [tool] name keeps the tool selected last (the calibration file).
    config.write_text(config.read_text().replace('name = "truth"', ""))
    daemon = Daemon(config)
    try:
        restarted = query_status(daemon.endpoint)
    finally:
        daemon.stop()
    sim.stop()
    assert restarted["tool"] == "heavier"
    assert restarted["calibration_id"] == after["calibration_id"]
