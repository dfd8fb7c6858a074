"""Stress: every stress of the harness for a full minute, each compensated sample judged.

For each stress (CPU-bound neighbours with the daemon on the normal scheduler and on
SCHED_FIFO, the tracker's stream held and released in bursts, F/T datagrams in bursts, a
starved sim, a stalled subscriber) the virtual cell, the daemon and a JSON subscriber run
for ``--seconds`` in the paper scenario's free rotation, and every published compensated
sample is judged against the cell's truth (``ftbridge.sim_devices.judge``). Printed and
written to ``bench/stress-results.json``: per stress, the share of records published
unflagged, flagged, held and dropped, the unflagged samples outside their error (the
invariant: none) and the worst error.

    python bench/stress.py                      # every stress, 60 s each (make stress)
    python bench/stress.py --seconds 20 cpu-hogs
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

# The harness is the test suite's (tests/stress_run.py), run here for longer.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from stress_run import STRESSES, run_stress

RESULTS = Path(__file__).resolve().parent / "stress-results.json"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help=f"stresses (default all: {', '.join(STRESSES)})")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    names = args.names or list(STRESSES)
    unknown = sorted(set(names) - set(STRESSES))
    if unknown:
        parser.error(f"unknown stress {', '.join(unknown)}")
    results: dict[str, object] = {
        "utc": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "seconds": args.seconds,
        "interpreter": sys.version.split()[0],
        "stresses": {},
    }
    failed = False
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            verdict = run_stress(STRESSES[name], Path(tmp), args.seconds)
        print(f"{name}: {verdict.describe()}", flush=True)
        failed |= verdict.outside > 0 or verdict.bad_windows > 0
        stresses = results["stresses"]
        assert isinstance(stresses, dict)
        stresses[name] = {
            "records": verdict.expected,
            **{k: round(v, 4) for k, v in verdict.shares().items()},
            "flagged_by": verdict.flagged_by,
            "unflagged_outside_error": verdict.outside,
            "bad_windows": verdict.bad_windows,
            "worst_unflagged_error_N": round(verdict.worst_error_N, 4),
        }
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
