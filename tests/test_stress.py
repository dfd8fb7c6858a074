"""The invariant under stress: no compensated sample published without a flag lies outside
its error, judged sample by sample against the virtual cell's truth.

Each stress runs for a few seconds here (``make stress`` runs them for a minute each and
reports the shares, bench/stress.py). The stresses are the ones a cell PC meets: CPU-bound
neighbours (normal and SCHED_FIFO daemon), a tracker stream held and released in a burst,
F/T datagrams in bursts, a sim starved of CPU, a subscriber that stalls.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from stress_run import STRESSES, run_stress

#: Streaming time per stress (s): each schedule's hold or stop comes twice or more in it.
SECONDS = 6.0


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(STRESSES))
def test_no_unflagged_sample_outside_its_error(name: str, tmp_path: Path) -> None:
    verdict = run_stress(STRESSES[name], tmp_path, SECONDS)
    print(f"{name}: {verdict.describe()}")
    # The run streamed (how much of it arrives unflagged depends on the machine's load: the
    # shares are measured by make stress, not asserted here).
    assert verdict.unflagged + verdict.flagged > 200, verdict.describe()
    assert verdict.outside == 0, verdict.describe()
    assert verdict.bad_windows == 0, verdict.describe()
