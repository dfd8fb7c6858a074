"""The pipeline behind its inputs, deterministically: every compensated sample judged against
the virtual cell's truth (:mod:`ftbridge.sim_devices.judge`).

The drivers' samples of the paper scenario's free rotation are fed to the pipeline in the
order a host that falls behind receives them: the tracker's stream held for 1.5 s and
released in one burst (one receipt time for the whole burst, as one TCP read gives), and the
F/T stream read in batches by a starved process. The device clocks run on, so every sample
still carries its true time; a clock model that took the sustained lateness for a clock step
would re-reference on late samples and serve poses seconds old as fresh (the failure this
file guards against). Unlike tests/test_stress.py this does not depend on the machine's load.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from driver_streams import driver_samples, paper_world, run_pipeline, truth_calibration

from ftbridge.daemon.runtime.pipeline import _settling_samples
from ftbridge.daemon.wire.messages import Flag, WrenchSample
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED
from ftbridge.drivers.base import Stamped
from ftbridge.estimator.kalman import KalmanParams
from ftbridge.sim_devices.judge import judge

pytestmark = pytest.mark.offline

#: The scenario's free rotation (15 deg/s spin with swings), 12 s of it.
START_S, END_S = 96.0, 108.0
#: The first F/T record's sequence (driver_samples numbers them from 5000, 1 ms apart).
FIRST_SEQUENCE = 5000


def _received_late(
    samples: list[tuple[int, Stamped[Any]]], rank: int, hold_s: float, period_s: float
) -> None:
    """Hold stream ``rank`` for ``hold_s`` of every ``period_s`` (from 3 s on) and release
    what was held at once: one receipt time, 2 us apart (in place)."""
    t0 = min(s.host_ns for _, s in samples)
    for k, (r, s) in enumerate(samples):
        if r != rank:
            continue
        elapsed_s = (s.host_ns - t0) / 1e9 - 3.0
        if elapsed_s < 0 or elapsed_s % period_s >= hold_s:
            continue
        release_ns = t0 + round((3.0 + (elapsed_s // period_s) * period_s + hold_s) * 1e9)
        samples[k] = (r, Stamped(release_ns + k * 2, s.sequence, s.device_time_ns, s.payload))


def _run(samples: list[tuple[int, Stamped[Any]]]) -> list[WrenchSample]:
    world = paper_world(seed=3)
    # As the daemon receives them: by receipt, poses first on a tie.
    received = sorted(samples, key=lambda e: (e[1].host_ns, e[0]))
    _, sink = run_pipeline(received, truth_calibration(world))
    return sink.wrench_samples(TOPIC_WRENCH_COMPENSATED)


def _streams() -> list[tuple[int, Stamped[Any]]]:
    world = paper_world(seed=3)
    data = world.sample_dataset(end_s=END_S, start_s=START_S)
    return driver_samples(data, np.random.default_rng(5))


def test_a_held_tracker_stream_is_late_not_wrong() -> None:
    samples = _streams()
    _received_late(samples, rank=0, hold_s=1.5, period_s=4.0)  # the tracker
    _received_late(samples, rank=1, hold_s=1.5, period_s=4.0)  # and the robot with it
    published = _run(samples)

    world = paper_world(seed=3)
    # sensor_seq counts F/T records 1 ms apart from START_S
    verdict = judge(world, START_S - FIRST_SEQUENCE / 1000.0, published, internal_rate_hz=1000.0)
    assert verdict.outside == 0, verdict.describe()
    assert verdict.bad_windows == 0, verdict.describe()
    # Outside the holds (37 % of the run), the filter's settling time after each (0.6 s:
    # it resumes from its state before the hold, predicted over 1.5 s) and the first 2.6 s
    # (the clocks and the filter settle) the poses are there and the samples go out
    # unflagged.
    assert verdict.unflagged > 0.25 * verdict.expected, verdict.describe()
    # In the holds the poses are missing: held (stale), never served as fresh.
    assert verdict.held > 0.2 * verdict.expected, verdict.describe()
    assert all(Flag.TIME_UNCERTAIN not in s.flags for s in published[3000:])


def _lose_poses(hold_s: float, period_s: float) -> list[tuple[int, Stamped[Any]]]:
    """The streams with the tracker's and the robot's records lost for ``hold_s`` of every
    ``period_s`` from 3 s on (a device that skips what it could not send in time)."""
    samples = _streams()
    t0 = min(s.host_ns for _, s in samples)

    def lost(rank: int, stamped: Stamped[Any]) -> bool:
        elapsed_s = (stamped.host_ns - t0) / 1e9 - 3.0
        return rank in (0, 1) and elapsed_s >= 0 and elapsed_s % period_s < hold_s

    return [(r, s) for r, s in samples if not lost(r, s)]


#: The flags of a sample of a recovery: filter_settling, the pose maybe extrapolated.
_RECOVERING = {Flag.FILTER_SETTLING, Flag.POSE_EXTRAPOLATED}


def _recoveries(published: list[WrenchSample]) -> list[tuple[int, int]]:
    """(samples held, samples flagged filter_settling right after) of every stale run."""
    flags = [set(s.flags) for s in published]
    runs: list[tuple[int, int]] = []
    k = 0
    while k < len(flags):
        if Flag.POSE_STALE not in flags[k]:
            k += 1
            continue
        start = k
        while k < len(flags) and Flag.POSE_STALE in flags[k]:
            k += 1
        held = k - start
        start = k
        while k < len(flags) and Flag.FILTER_SETTLING in flags[k] and flags[k] <= _RECOVERING:
            k += 1
        runs.append((held, k - start))
    return runs


def test_pose_records_lost_in_short_runs_flag_their_gaps_and_as_long_after() -> None:
    """The tracker and the robot lose 40 ms of records every 0.5 s: the F/T samples in each
    gap are held and flagged pose_stale. The hold feeds the filter nothing; it resumes
    predicted over the gap, and its output is flagged filter_settling about as long as the
    gap lasted -- not for the filter's whole settling time (0.6 s, which would flag the
    whole run) -- and every sample is within its error."""
    published = _run(_lose_poses(hold_s=0.04, period_s=0.5))

    world = paper_world(seed=3)
    verdict = judge(world, START_S - FIRST_SEQUENCE / 1000.0, published, internal_rate_hz=1000.0)
    assert verdict.outside == 0, verdict.describe()
    assert verdict.bad_windows == 0, verdict.describe()
    after = published[3000:]
    allowed = {Flag.POSE_STALE, Flag.POSE_EXTRAPOLATED, Flag.FILTER_SETTLING}
    assert all(set(s.flags) <= allowed for s in after), verdict.describe()
    recoveries = _recoveries(after)
    assert len(recoveries) == 18, recoveries  # each gap longer than the sync's limit
    assert all(held > 10 for held, _ in recoveries), recoveries
    assert all(settling == held + 1 for held, settling in recoveries), recoveries
    unflagged = sum(set(s.flags) <= {Flag.POSE_EXTRAPOLATED} for s in after)
    assert unflagged > 0.85 * len(after), verdict.describe()


def test_after_a_long_loss_of_poses_the_filter_is_flagged_for_its_settling_time() -> None:
    """1.5 s of every 4 s without poses: the filter resumes predicted over 1.5 s, its gain
    near 1, and its output is the sensor's unfiltered noise until it has settled again:
    flagged filter_settling for the filter's settling time (0.6 s at 1000 Hz)."""
    published = _run(_lose_poses(hold_s=1.5, period_s=4.0))

    world = paper_world(seed=3)
    verdict = judge(world, START_S - FIRST_SEQUENCE / 1000.0, published, internal_rate_hz=1000.0)
    assert verdict.outside == 0, verdict.describe()
    recoveries = _recoveries(published[3000:])
    assert len(recoveries) == 3, recoveries  # the third hold lasts to the end of the run
    settle = _settling_samples(KalmanParams(rate_hz=1000.0))
    assert 500 < settle < 700
    assert all(held > 1400 and settling == settle + 1 for held, settling in recoveries[:2]), (
        recoveries
    )


def test_a_starved_reader_of_the_force_stream_is_late_not_wrong() -> None:
    """From 3 s on the F/T stream is read by a process that wakes 20-300 ms late, a batch at a
    time: every sample late, by amounts that change from read to read."""
    samples = _streams()
    rng = np.random.default_rng(6)
    t0 = min(s.host_ns for _, s in samples)
    wake_ns = t0 + 3 * 10**9
    for k, (rank, s) in enumerate(samples):
        if rank != 2 or s.host_ns < t0 + 3 * 10**9:
            continue
        while wake_ns < s.host_ns:
            wake_ns += int(rng.uniform(20e6, 300e6))
        samples[k] = (rank, Stamped(wake_ns + k * 2, s.sequence, s.device_time_ns, s.payload))
    published = _run(samples)

    world = paper_world(seed=3)
    verdict = judge(world, START_S - FIRST_SEQUENCE / 1000.0, published, internal_rate_hz=1000.0)
    assert verdict.outside == 0, verdict.describe()
    assert verdict.bad_windows == 0, verdict.describe()
    assert verdict.unflagged > 0.5 * verdict.expected, verdict.describe()
