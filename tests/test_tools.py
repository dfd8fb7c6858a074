"""The tool library: named payloads stored beside the calibration, switched by ``srv/tool``.

The store is checked on its own (persistence across a new instance -- what a restart
sees --, versions, refusals); the switch end to end with ``ftbridge sim``, ``ftbridge run``
and zenoh sessions on loopback: the status names the tool, every compensated sample names
the tool it was compensated for, the samples after a switch are flagged settling, an
unknown name is refused, and a restart keeps the tool last selected.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from driver_streams import paper_world, truth_calibration
from paper_case import paper_cell
from sim_process import Daemon, SimLauncher, SimProcess, daemon_config
from test_daemon_e2e import query, query_status
from test_identify_service import NoSink, fill_history
from test_inertial import compensated_free_rotation, window_errors

from ftbridge.daemon.calibrate.command import CalibrateOptions, run_calibrate
from ftbridge.daemon.calibration import Calibration, CalibrationError, CalibrationStore
from ftbridge.daemon.config import Config, ServicesSection, StateConfig
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.runtime.services import ServiceRefusedError, Services
from ftbridge.daemon.tools import (
    Tool,
    ToolLibrary,
    UnknownToolError,
    inertial_note,
    tool_of,
    with_tool,
)
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.estimator.dataset import write_dataset
from ftbridge.estimator.frames import make_transform
from ftbridge.estimator.kalman import KalmanParams, filter_characteristics
from ftbridge.estimator.payload import PayloadParams
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World


def payload(weight_N: float, cog_z_m: float = 0.05) -> PayloadParams:
    return PayloadParams(weight_N, np.array([0.0, 0.0, cog_z_m]), np.ones(3), np.zeros(3))


@pytest.mark.offline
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


@pytest.mark.offline
def test_an_unknown_tool_is_refused_naming_the_known_ones(tmp_path: Path) -> None:
    library = ToolLibrary(tmp_path)
    library.store(Tool("gripper", payload(40.0)))
    with pytest.raises(UnknownToolError, match=r"unknown tool 'drill'.*gripper"):
        library.load().get("drill")


@pytest.mark.offline
@pytest.mark.parametrize(
    "text",
    [
        "not json",
        '{"format": 2, "version": 1, "tools": {}}',
        '{"format": 1, "version": 1, "tools": {"g": {"payload": {"weight_N": -1,'
        ' "cog_m": [0,0,0]}}}}',
        '{"format": 1, "version": 1, "tools": {"g": {"payload": {"weight_N": 1, "cog_m": [0,0,0]},'
        ' "inertia_kgm2": [1, 2]}}}',
        '{"format": 1, "version": 1, "tools": {"g": {"payload": {"weight_N": 1, "cog_m": [0,0,0]},'
        ' "inertia_kgm2": ["a", 0, 0, 0, 0, 0]}}}',
    ],
)
def test_a_damaged_library_is_refused(tmp_path: Path, text: str) -> None:
    (tmp_path / "tools.json").write_text(text)
    with pytest.raises(CalibrationError, match=r"tools\.json"):
        ToolLibrary(tmp_path).load()


@pytest.mark.offline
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


def identify_services(
    tmp_path: Path, calibration: Calibration | None
) -> tuple[Services, CalibrationStore]:
    """The services over a pipeline (driver never started) holding the paper cell's input."""
    cell = paper_cell()
    store = CalibrationStore(tmp_path)
    if calibration is not None:
        calibration = store.replace(calibration, expected_version=0)
    pipeline = Pipeline(
        ft=NetFtDriver(NetFtConfig(host="127.0.0.1")),
        tracker=None,
        robot=None,
        calibration=calibration,
        sink=NoSink(),
        history=fill_history(cell, seed=3),
    )
    return Services(pipeline, store, ServicesSection(allow_identify=True)), store


@pytest.mark.offline
def test_an_identification_is_stored_under_a_tool_name(tmp_path: Path) -> None:
    cell = paper_cell()
    start = Calibration(payload(150.0), None, None, cell.A_T_S)
    srv, store = identify_services(tmp_path, start)
    reply = srv.identify(json.dumps({"tool": "gripper", "apply": True}).encode(), "")
    assert reply["tool"] == {"name": "gripper", "library_version": 1}
    entry = ToolLibrary(tmp_path).load().get("gripper")
    assert abs(entry.payload.weight_N - cell.payload.weight_N) < 0.02
    assert entry.source == "srv/identify"
    stored = store.load()
    assert stored is not None
    assert stored.tool == "gripper"  # applied: the calibration names the tool it holds
    assert stored.payload.weight_N == entry.payload.weight_N


@pytest.mark.offline
def test_without_tmac_to_sensor_nothing_is_stored_unless_identity_is_chosen(
    tmp_path: Path,
) -> None:
    srv, store = identify_services(tmp_path, Calibration(payload(150.0)))
    for request in ({"apply": True}, {"tool": "gripper"}):
        with pytest.raises(ServiceRefusedError, match="calibrate tmac-sensor"):
            srv.identify(json.dumps(request).encode(), "")
    assert store.load().A_T_S is None  # type: ignore[union-attr]
    assert ToolLibrary(tmp_path).load().version == 0
    srv.identify(json.dumps({"apply": True, "tmac_to_sensor": "identity"}).encode(), "")
    np.testing.assert_array_equal(store.load().A_T_S, np.eye(4))  # type: ignore[union-attr]


# --- end to end ---------------------------------------------------------------------------


@pytest.fixture
def start_sim() -> Iterator[Callable[..., SimProcess]]:
    launcher = SimLauncher()
    yield launcher.start
    launcher.close()


#: The compensated output's settling flag after a calibration change, in samples: the
#: default filter's settling time (to 2 %) at 1000 Hz.
SETTLE = math.ceil(
    1000.0 * max(filter_characteristics(KalmanParams(), c).settling_time_s for c in (0, 3))
)


def _suspect(sample: dict[str, Any]) -> bool:
    """A flag that says the compensated value is not to be trusted yet."""
    return bool({"filter_settling", "time_uncertain", "pose_stale"} & set(sample["flags"]))


def settled(got: list[dict[str, Any]]) -> bool:
    """The newest sample is past the switch's settling time, and 300 samples more."""
    tools = [s["tool"] for s in got]
    if "heavier" not in tools:
        return False
    seq0 = got[tools.index("heavier")]["seq"]
    return bool(got[-1]["seq"] - seq0 > SETTLE + 300)


class Compensated:
    """A zenoh subscriber of this process on ``wrench/compensated`` (JSON)."""

    def __init__(self, endpoint: str) -> None:
        from ftbridge.daemon.runtime.zenoh_session import open_session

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

    def wait_for(
        self, done: Callable[[list[dict[str, Any]]], bool], timeout_s: float = 30.0
    ) -> None:
        """Until ``done(samples so far)``; polled, the samples come at 1 kHz."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if done(self.samples):
                    return
            time.sleep(0.05)
        raise AssertionError(f"not done after {len(self.samples)} compensated samples")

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
            # after start-up: the clocks settle in 2 s, the filter in its settling time
            compensated.wait_for(
                lambda got: len(got) > 100 and not any(_suspect(x) for x in got[-100:])
            )
            with pytest.raises(
                AssertionError, match=r"unknown tool 'drill'; the library holds: heavier, truth"
            ):
                query(daemon.endpoint, "tool", {"select": "drill"})
            probe = {"weight_N": 5.0, "cog_m": [0.0, 0.0, 0.04]}
            added = query(daemon.endpoint, "tool", {"store": "probe", "payload": probe})
            reply = query(daemon.endpoint, "tool", {"select": "heavier"})
            compensated.wait_for(lambda got: got[-1]["tool"] == "heavier" and settled(got))
        finally:
            samples = compensated.close()
        after = query_status(daemon.endpoint)
        listing = query(daemon.endpoint, "tool")
    finally:
        daemon.stop()

    assert reply["active"] == "heavier"
    assert after["tool"] == "heavier" == listing["active"]
    assert after["calibration_id"] == reply["calibration"]["id"] != before["calibration_id"]
    assert added == {"stored": "probe", "library_version": 3}
    assert sorted(listing["tools"]) == ["heavier", "probe", "truth"]
    assert listing["tools"]["probe"]["source"] == "srv/tool"
    # Every sample names one tool; the switch happens once, at one sample.
    tools = [s["tool"] for s in samples]
    assert set(tools) == {"truth", "heavier"}
    first = tools.index("heavier")
    assert all(t == "truth" for t in tools[:first])
    assert all(t == "heavier" for t in tools[first:])
    # Settled before the switch; the filter restarts at it: the new tool's samples are
    # flagged settling for the filter's settling time (SETTLE samples by seq), then not.
    assert not _suspect(samples[first - 1])
    seq0 = samples[first]["seq"]
    within = [s for s in samples[first:] if s["seq"] - seq0 < SETTLE]
    assert within
    assert all("filter_settling" in s["flags"] for s in within)
    # After it, compensated with the heavier payload: what the sim's truth says that leaves
    # -- the 20 N the payload says more, along the true gravity, plus the payload's inertial
    # load (no inertia is removed here) -- one tool's payload, no mix of the two. The
    # tolerance is the filter's lag (56 ms) on a gravity term turning at up to 3 rad/s.
    clean = [s for s in samples[first:] if s["seq"] - seq0 >= SETTLE and not _suspect(s)]
    assert clean
    t_world = np.array([s["t_ns"] for s in clean]) / 1e9 - sim.world.start_s
    true_load = sim.world.load_truth(t_world)
    expected = -20.0 / truth.payload.weight_N * true_load.gravity[:, :3] + true_load.inertial[:, :3]
    error = np.linalg.norm(np.array([s["force"] for s in clean]) - expected, axis=1)
    assert error.max() < 3.0, error.max()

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


@pytest.mark.offline
def test_calibrate_payload_stores_the_solved_payload_under_a_tool_name(tmp_path: Path) -> None:
    world = World(load_scenario("paper"), 2, start_s=0.0)
    write_dataset(world.sample_dataset(end_s=41.0, start_s=1.5), tmp_path / "data")
    state = tmp_path / "state"
    config = Config(state=StateConfig(state))
    out = io.StringIO()
    options = CalibrateOptions("payload", source=tmp_path / "data", plot=False, tool="probe")
    report = run_calibrate(config, options, out)
    assert report["tool"] == {"name": "probe", "library_version": 1}
    entry = ToolLibrary(state).load().get("probe")
    assert abs(entry.payload.weight_N - world.truth.payload.weight_N) < 0.1
    stored = CalibrationStore(state).load()
    assert stored is not None
    assert stored.tool == "probe"
    assert stored.payload.weight_N == entry.payload.weight_N


@pytest.mark.offline
def test_a_switch_drops_the_old_payloads_covariance_and_the_library_keeps_inertia() -> None:
    J = [[0.3, 0.01, 0.0], [0.01, 0.28, 0.0], [0.0, 0.0, 0.22]]  # as identification stores it
    heavy = Calibration(
        payload(176.0),
        np.eye(4),
        effects={"inertial": {"mass_kg": 176.0 / 9.80665, "inertia_kgm2": J}},
        payload_covariance=np.eye(12) * 1e-6,
    )
    light = with_tool(heavy, Tool("probe", payload(19.6)), "test")
    assert light.payload_covariance is None  # no bound rather than the other payload's
    assert tool_of(heavy, "heavy", "test").inertia_kgm2 == (0.3, 0.28, 0.22, 0.01, 0.0, 0.0)
    # a calibration's own form (identify, calibrate): the 3x3 tensor
    J = [[0.3, 0.01, -0.02], [0.01, 0.28, 0.015], [-0.02, 0.015, 0.22]]
    tensor = replace(heavy, effects={"inertial": {"mass_kg": 17.95, "inertia_kgm2": J}})
    assert tool_of(tensor, "heavy", "test").inertia_kgm2 == (0.3, 0.28, 0.22, 0.01, -0.02, 0.015)


@pytest.mark.offline
def test_a_switch_compensates_the_new_tools_inertia_or_none_never_the_old_ones() -> None:
    # The calibration in use holds a heavy tool's inertial terms (twice the paper payload's
    # mass, three times its inertia); a switch to the paper payload -- the virtual cell's
    # true one -- must compensate the free rotation with that payload's mass and inertia,
    # judged against the sim's truth at the free rotation's goal (test_inertial).
    world = paper_world(seed=3)
    truth = truth_calibration(world)
    J = np.asarray(world.scenario.payload.inertia_kgm2)
    mass = truth.payload.weight_N / 9.80665
    heavy = replace(
        truth,
        payload=replace(truth.payload, weight_N=2.0 * truth.payload.weight_N),
        effects={"inertial": {"mass_kg": 2.0 * mass, "inertia_kgm2": (3.0 * J).tolist()}},
    )
    six = (J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2])
    switched = with_tool(heavy, Tool("paper", truth.payload, tuple(float(v) for v in six)), "t")
    F, T = window_errors(compensated_free_rotation(switched, Config()))
    assert F.max() < 0.15, F.max()
    assert T.max() < 0.02, T.max()
    # A tool without inertia in the library: no inertial terms (not the heavy tool's), said so.
    bare = Tool("bare", truth.payload)
    assert "inertial" not in with_tool(heavy, bare, "t").effects
    assert "inertial compensation off" in inertial_note(bare)


@pytest.mark.offline
def test_a_request_with_a_key_the_service_does_not_read_is_refused_and_stores_nothing(
    tmp_path: Path,
) -> None:
    # A misspelt "inertia_kgm2" would store the tool without its inertia, and a misspelt
    # "F0_N" zero offsets: each is refused with the key it should have been.
    store = CalibrationStore(tmp_path)
    current = store.replace(Calibration(payload(150.0), np.eye(4)), expected_version=0)
    pipeline = Pipeline(
        ft=NetFtDriver(NetFtConfig(host="127.0.0.1")),
        tracker=None,
        robot=None,
        calibration=current,
        sink=NoSink(),
    )
    srv = Services(pipeline, store, ServicesSection(allow_tool=True, allow_calibration_set=True))
    good = payload(20.0).to_dict()
    misspelt = [
        ({"store": "probe", "payload": good, "inertia": [0.1] * 6}, "did you mean 'inertia_kgm2'"),
        ({"store": "probe", "payload": {**good, "F0": [1.0, 0, 0]}}, "did you mean 'F0_N'"),
    ]
    for request, hint in misspelt:
        with pytest.raises(ServiceRefusedError, match=hint):
            srv.tool(json.dumps(request).encode(), "")
    assert ToolLibrary(tmp_path).load().tools == {}
    with pytest.raises(ServiceRefusedError, match=r"tool\.store: unknown key"):
        srv.tool(json.dumps({"select": "probe", "store": "probe", "payload": good}).encode(), "")
    document = current.to_json()
    frames = {**document["frames"], "tracker_to_bas": document["frames"]["tracker_to_base"]}
    del frames["tracker_to_base"]
    request = {"set": {**document, "frames": frames}, "expected_version": current.version}
    before = store.path.read_bytes()
    with pytest.raises(ServiceRefusedError, match="did you mean 'tracker_to_base'"):
        srv.calibration(json.dumps(request).encode(), "")
    assert store.path.read_bytes() == before
    # The same payload under another tmac_to_sensor was identified under the old one: set,
    # it is marked invalid, and a document that leaves the mark out does not clear it.
    moved = replace(current, A_T_S=make_transform(np.eye(3), np.array([0.0, 0.0, 0.01])))
    request = {"set": moved.to_json(), "expected_version": current.version}
    reply = srv.calibration(json.dumps(request).encode(), "")
    assert "another tmac_to_sensor" in reply["calibration"]["payload_invalid"]
    document = {k: v for k, v in reply["calibration"].items() if k != "payload_invalid"}
    request = {"set": document, "expected_version": reply["calibration"]["version"]}
    again = srv.calibration(json.dumps(request).encode(), "")
    assert again["calibration"]["payload_invalid"] == reply["calibration"]["payload_invalid"]
    # the same requests spelt right are taken
    srv.tool(
        json.dumps({"store": "probe", "payload": good, "inertia_kgm2": [0.1] * 6}).encode(), ""
    )
    assert ToolLibrary(tmp_path).load().get("probe").inertia_kgm2 == (0.1,) * 6


@pytest.mark.offline
def test_a_tool_identified_under_another_tmac_to_sensor_is_not_compensated() -> None:
    # calibrate tmac-sensor moved A_T_S; the current tool was identified again (the mark
    # cleared), but a library entry identified before the move would be compensated with a
    # gravity direction off by the change: it comes in marked invalid.
    old_A_T_S = make_transform(np.eye(3), np.array([0.0, 0.0, 0.05]))
    new_A_T_S = make_transform(np.eye(3), np.array([0.0, 0.0, 0.06]))
    before = Calibration(payload(150.0), np.eye(4), A_T_S=old_A_T_S)
    entry = tool_of(before, "gripper", "srv/identify")
    stored = Tool.from_json("gripper", json.loads(json.dumps(entry.to_json())))
    assert stored.tmac_to_sensor == entry.tmac_to_sensor == tuple(old_A_T_S.ravel())
    now = Calibration(payload(120.0), np.eye(4), A_T_S=new_A_T_S, tool="probe")
    switched = with_tool(now, entry, "test")
    assert "identified under another tmac_to_sensor" in switched.payload_invalid
    # identified under the transform in use: valid, and it clears a mark the old payload had
    again = tool_of(replace(before, A_T_S=new_A_T_S), "gripper", "srv/identify")
    marked = replace(now, payload_invalid="the payload was identified under another one")
    assert with_tool(marked, again, "test").payload_invalid == ""
    # an entry stored by hand records none: the calibration's mark stays as it was
    assert with_tool(marked, Tool("bare", payload(20.0)), "test").payload_invalid
    assert with_tool(now, Tool("bare", payload(20.0)), "test").payload_invalid == ""
