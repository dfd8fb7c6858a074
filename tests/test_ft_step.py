"""``FtStep``, the compiled twin of ``Pipeline._process`` (``common/_ft_step.c``), against
the Python path on the same streams.

Each case runs the daemon's pipeline over the virtual cell's streams with an edge made to
happen (lost samples, fault and saturation words, a counter that restarts, stale and
extrapolated poses, the robot standing in for the tracker, a NaN wrench, a NaN pose, the
control outputs, a sink that wants some topics only, the robot alone, samples without a
device clock, a calibration set again, a UTC the encoder declines, a sink that fails, a
hold longer than the filter's settling time, a hold across a counter restart),
three ways: the Python path alone, the twin wherever it covers the configuration, and the
two taking random turns sample by sample (three seeds). The three must publish the same
bytes, refuse the same samples, count the same, and leave the pipeline, its filters, its
clock model and its synchroniser in the same state: the twin keeps its state where the
Python path does, so either may take the next sample.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import pytest
from driver_streams import (
    FT,
    ROBOT,
    TRACKER,
    driver_samples,
    offline_pipeline,
    paper_world,
    truth_calibration,
)
from test_pipeline_bytes import (
    BytesSink,
    Events,
    _faults,
    _nan_pose,
    _nan_wrench,
    _no_device_clock,
    _pose_outage,
    _streams,
)

from ftbridge import sample_core
from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config, ControlSection
from ftbridge.daemon.runtime.pipeline import Pipeline

pytestmark = [
    pytest.mark.offline,
    pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON),
]


def _control_outputs() -> Config:
    """Every control output, without the per-sample bound (which the twin leaves to the
    Python path)."""
    return dataclasses.replace(
        Config(), control=ControlSection(tcp_position_m=(0.01, 0.0, 0.2), tcp_axes="base")
    )


def _robot_only(calibration: Calibration) -> Calibration:
    return dataclasses.replace(calibration, A_T_S=None)


def _some_without_device_clock(events: Events) -> Events:
    """Every 50th F/T sample without a device clock (the Python path takes those)."""
    out: Events = []
    for k, (rank, stamped) in enumerate(events):
        if rank == FT and k % 50 == 0:
            stamped = dataclasses.replace(stamped, device_time_ns=None)
        out.append((rank, stamped))
    return out


def _outage(start_s: float, end_s: float) -> Callable[[Events], Events]:
    """Both pose streams silent from ``start_s`` to ``end_s`` after the first event."""

    def edit(events: Events) -> Events:
        first = events[0][1].host_ns
        return [
            (rank, stamped)
            for rank, stamped in events
            if rank == FT or not start_s * 1e9 < stamped.host_ns - first < end_s * 1e9
        ]

    return edit


def _held_across_restart(events: Events) -> Events:
    """The poses out while the F/T counter restarts (the hold ends on a device clock that
    went back)."""
    out: Events = []
    ft = 0
    for rank, stamped in _outage(7.8, 8.3)(events):
        if rank == FT:
            ft += 1
            if ft >= 8000:
                device = stamped.device_time_ns
                assert device is not None
                stamped = dataclasses.replace(stamped, device_time_ns=device - 7_950_000_000)
        out.append((rank, stamped))
    return out


@functools.cache
def _settled_cell_streams() -> tuple[tuple[tuple[int, Any], ...], Calibration]:
    """Ten seconds of the cell's streams: long enough for every clock model to settle
    (in the 3.2 s of the other cases most samples are flagged time_uncertain, which
    would hide how long a hold flags the samples after it)."""
    world = paper_world(11)
    data = world.sample_dataset(start_s=2.0, end_s=12.0)
    return tuple(driver_samples(data, np.random.default_rng(3))), truth_calibration(world)


class Case(NamedTuple):
    """An edge case: what is done to the streams, the calibration, the configuration and
    the sink."""

    edit: Callable[[Events], Events] = lambda events: events
    calibrate: Callable[[Calibration], Calibration] = lambda calibration: calibration
    config: Config | None = None
    #: The topics the sink wants (None: every one).
    topics: frozenset[str] | None = None
    #: UTC minus the monotonic clock (one beyond uint64 the encoder declines).
    utc_offset_ns: int = 1_750_000_000 * 10**9
    #: The stream's event at which the calibration is set again (None: never).
    recalibrate_at: int | None = None
    #: The sink's ``wants`` raises from this call on, for 20 calls (None: never).
    failing_wants: int | None = None
    #: Ten seconds of the streams, every clock settled, instead of 3.2.
    settled: bool = False


CASES: dict[str, Case] = {
    "plain": Case(),
    "faults": Case(_faults),
    "pose_outage": Case(_pose_outage),
    "no_device_clock": Case(_no_device_clock),
    "some_without_device_clock": Case(_some_without_device_clock),
    "nan_wrench": Case(_nan_wrench),
    "nan_pose": Case(_nan_pose, config=_control_outputs()),
    "control_outputs": Case(_pose_outage, config=_control_outputs()),
    "some_topics": Case(_faults, topics=frozenset({"wrench/compensated", "pose/sensor"})),
    "robot_only": Case(_pose_outage, _robot_only),
    "recalibrated": Case(_pose_outage, recalibrate_at=4000),
    "encoder_declines": Case(utc_offset_ns=2**64),
    "sink_raises": Case(_faults, failing_wants=9000),
    # held for longer than the filter's settling time: the recovery is the settling time
    "long_outage": Case(_outage(7.0, 8.4), settled=True),
    "held_across_restart": Case(_held_across_restart, settled=True),
}


class FailingSink(BytesSink):
    """A sink whose ``wants`` raises for a stretch of calls (a failure below the pipeline)."""

    def __init__(self, topics: frozenset[str] | None, fail_from: int | None) -> None:
        super().__init__(True, topics)
        self.calls = 0
        self.fail_from = fail_from

    def wants(self, topic: str) -> bool:
        self.calls += 1
        if self.fail_from is not None and self.fail_from <= self.calls < self.fail_from + 20:
            raise RuntimeError("the sink failed")
        return super().wants(topic)


#: The pipeline's per-sample state, where both paths keep it.
_STATE = (
    "_seq",
    "_sensor_seq",
    "_last_ft_device_ns",
    "_ft_period_ns",
    "_held",
    "_held_since_ns",
    "_ext_suspect_until",
    "_motion_source",
    "_tracker_clock_settled",
    "_robot_clock_settled",
)
_FILTER_STATE = ("_x0", "_x1", "_last_t_ns", "_initialised")


def _plain(value: Any) -> Any:
    """``value`` comparable with ``==`` (arrays as nested lists, NaN as a string)."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, float) and value != value:
        return "nan"
    return value


def _state(pipeline: Pipeline) -> dict[str, Any]:
    state = {name: getattr(pipeline, name) for name in _STATE}
    state["last_raw"] = _plain(pipeline._last_raw)
    state["last_compensated"] = _plain(pipeline._last_compensated)
    state["last_pose"] = _plain(pipeline._last_pose)
    for label, kalman in (("raw", pipeline._filter_raw), ("ext", pipeline._filter_ext)):
        for name in _FILTER_STATE:
            state[f"{label}{name}"] = _plain(getattr(kalman, name))
    state["counters"] = dataclasses.asdict(pipeline.counters)
    control = pipeline._control
    state["control"] = [_plain(control.last_external), control.nonfinite, control.tcp_unserved]
    assert pipeline._sync is not None
    state["sync"] = dataclasses.asdict(pipeline._sync.counters())  # one lookup per sample
    state["ft_clock"] = _plain(dataclasses.astuple(pipeline._ft_clock.state()))
    return state


def _run(case: str, turns: str, seed: int = 7) -> tuple[list[Any], list[int], dict[str, Any], int]:
    """The case's published bytes, refused samples, final state, and the samples the twin
    processed; ``turns``: ``python`` (the twin never), ``compiled`` (always, where it
    covers the configuration) or ``mixed`` (random turns of ``seed``)."""
    edit, calibrate, config, topics, utc_offset_ns, recalibrate_at, failing_wants, settled = CASES[
        case
    ]
    if settled:
        cached, calibration = _settled_cell_streams()
        events = list(cached)
    else:
        events, calibration = _streams()
    sink = FailingSink(topics, failing_wants)
    with sample_core.using("compiled"):
        pipeline = offline_pipeline(calibrate(calibration), sink, config)
    pipeline._utc_offset_ns = utc_offset_ns
    twin = pipeline._step
    assert twin is not None  # every case is one the twin covers
    done = 0
    # the motion estimate's restarts (a change of pose source), which the state does not
    # show where nothing uses the rest detector
    restarts: list[int] = []
    reset_rest = pipeline._rest.reset

    def counted_reset() -> None:
        restarts.append(pipeline._seq)
        reset_rest()

    pipeline._rest.reset = counted_reset  # type: ignore[method-assign]

    def counted(p: Pipeline, stamped: Any) -> bool:
        nonlocal done
        assert twin is not None
        try:
            processed: bool = twin(p, stamped)
        except Exception:
            done += 1  # it took the sample, and raised where the Python path raises
            raise
        done += processed
        return processed

    rng = np.random.default_rng(seed)
    refused: list[int] = []
    for k, (rank, stamped) in enumerate(edit(events)):
        if k == recalibrate_at:
            with sample_core.using("compiled"):
                pipeline.set_calibration(calibrate(calibration))
            twin = pipeline._step
            assert twin is not None
        if rank == TRACKER:
            pipeline.add_tracker_sample(stamped)
        elif rank == ROBOT:
            pipeline.add_robot_sample(stamped)
        else:
            assert rank == FT
            use_twin = turns == "compiled" or (turns == "mixed" and rng.random() < 0.5)
            pipeline._step = counted if use_twin else None
            try:
                pipeline.process_ft_sample(stamped)
            except (ValueError, RuntimeError):  # refused, or the sink failed
                refused.append(k)
    return sink.out, refused, {**_state(pipeline), "motion_restarts": restarts}, done


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_twin_publishes_counts_and_leaves_the_state_as_the_python_path(case: str) -> None:
    reference = _run(case, "python")
    for turns, seed in (("compiled", 0), ("mixed", 7), ("mixed", 8), ("mixed", 9)):
        out, refused, state, done = _run(case, turns, seed)
        assert refused == reference[1], turns
        assert state == reference[2], turns
        assert out == reference[0], turns
        if case == "no_device_clock":
            assert done == 0  # no device clock: the Python path's
        else:
            assert done > (1000 if turns == "compiled" else 300), turns


def test_the_cases_reach_their_edges() -> None:
    """What each case is named for happens in it (else the comparison proves little)."""
    counters = {case: _run(case, "python")[2]["counters"] for case in CASES}
    assert counters["faults"]["saturated"]
    assert counters["faults"]["sensor_fault"]
    assert counters["faults"]["input_gaps"] >= 2
    assert counters["pose_outage"]["stale_pose"]
    assert counters["pose_outage"]["robot_pose"]
    assert counters["plain"]["time_uncertain"] > 0
    assert counters["nan_pose"]["no_pose_yet"] > counters["plain"]["no_pose_yet"]
    assert _run("nan_wrench", "python")[1]
    robot_only = counters["robot_only"]
    assert robot_only["robot_pose"] == robot_only["processed"] - robot_only["stale_pose"] > 0
    assert _run("pose_outage", "python")[2]["motion_restarts"]
    _, refused, state, _ = _run("encoder_declines", "python")  # the message refuses it then
    assert len(refused) == state["counters"]["processed"] > 0
    sink_failed = _run("sink_raises", "python")[1]
    assert 0 < len(sink_failed) <= 20
    assert counters["some_without_device_clock"]["processed"] == counters["plain"]["processed"]
    assert counters["long_outage"]["stale_pose"] > 600  # longer than the settling time (591)
    assert counters["held_across_restart"]["stale_pose"] > 0
    # the clocks settled before the hold, so what flags the samples after it is the hold
    assert counters["long_outage"]["time_uncertain"] < 3000 < counters["long_outage"]["processed"]


def test_the_twin_is_not_built_where_it_does_not_cover_the_configuration() -> None:
    _events, calibration = _streams()
    with sample_core.using("compiled"):
        covered = offline_pipeline(calibration, BytesSink(True))
        messages = offline_pipeline(calibration, BytesSink(False))  # the sink takes messages
        uncalibrated = offline_pipeline(None, BytesSink(True))
    with sample_core.using("python"):
        python = offline_pipeline(calibration, BytesSink(True))
    assert [p._step is not None for p in (covered, messages, uncalibrated, python)] == [
        True,
        False,
        False,
        False,
    ]
    built = []
    for again in (None, calibration):
        covered.set_calibration(again)
        built.append(covered._step is not None)
    assert built == [False, True]


def test_a_subclass_of_the_pipeline_gets_no_twin() -> None:
    # the twin calls Pipeline's own methods: an override would be bypassed
    class Traced(Pipeline):
        pass

    _events, calibration = _streams()
    with sample_core.using("compiled"):
        plain = offline_pipeline(calibration, BytesSink(True))
        traced = Traced(
            ft=plain._ft,
            tracker=plain._tracker,
            robot=plain._robot,
            calibration=calibration,
            sink=BytesSink(True),
            settings=plain._settings,
        )
    assert plain._step is not None
    assert traced._step is None


def test_the_twin_refuses_a_call_before_and_an_init_after_its_init() -> None:
    with sample_core.using("compiled"):
        core = sample_core.compiled()
    assert core is not None
    blank = core.FtStep.__new__(core.FtStep)
    with pytest.raises(RuntimeError, match="was not called"):
        blank.step(None, None)
    with pytest.raises(TypeError):
        core.FtStep(1, 2)
    _events, calibration = _streams()
    with sample_core.using("compiled"):
        pipeline = offline_pipeline(calibration, BytesSink(True))
    twin = pipeline._step
    assert twin is not None
    with pytest.raises(RuntimeError, match="initialised once"):
        twin.__self__.__init__()  # type: ignore[attr-defined]
