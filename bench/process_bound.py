"""How far a faster per-sample processing could bring the daemon: its end-to-end CPU with
``Pipeline._process`` reduced to what no implementation can leave out.

Issue 20's goals (1000 Hz at most twice the bare forwarder's CPU, 7000 Hz at most 50 % of a
core) were measured against the whole daemon; the route the issue names is a compiled
per-sample path. Before writing one this bounds what it could save: the same end-to-end
runs as :mod:`e2e_bench` (sim, daemon under ``SCHED_FIFO``, a subscriber of
``wrench/compensated``), alternating the daemon as it is with a *bounded* daemon whose
``_process`` only numbers each F/T sample and puts its raw wrench as a ``WrenchSample`` on
``wrench/compensated`` through the compiled encoder -- no clock model, flags, filters, pose
lookup, compensation or control outputs. Everything else runs as in production: the wait,
the drivers' reads and decoding, the tracker's samples into the synchroniser, the turn, the
status, zenoh. Whatever a compiled ``_process`` did, it would still put one message per
sample, so the bounded daemon's CPU is the least it could reach. Each pair is followed by
the bare forwarder (``bench/floor_forwarder.py``) against a new sim, as in
:mod:`e2e_bench`; CPU is the share of one core over the whole run. The two daemons
alternate in ABBA order (the daemon first in odd pairs, the bounded one in even pairs).

The bounded daemon is the installed package with that one method replaced when the process
starts, and its compiled twin (``FtStep``, which the turn calls before ``_process``) not
built: a ``sitecustomize`` module in a temporary directory put first on the daemon's
``PYTHONPATH`` (the daemon's only: the sim, the subscriber and the forwarder run as in
:mod:`e2e_bench`), active only in ``ftbridge run`` with ``FTBRIDGE_BENCH_BOUND`` naming a
file, which the replacement creates when it first processes a sample: every bounded run
must leave that file, and no other run. A sample
whose wrench the compiled encoder refuses (NaN) is not put. The bounded daemon's outputs
are not the daemon's (no compensation, no flags); only its CPU is used.

Usage::

    python bench/process_bound.py [--pairs 3] [--duration 20] [--modes 1000,7000] [--json P]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from e2e_bench import MODES, fifo_refused, run_floor, run_mode

#: The environment variable that makes ``ftbridge run`` the bounded daemon: the file it
#: creates once the replacement is in place.
BOUND_ENV = "FTBRIDGE_BENCH_BOUND"

#: The replacement, imported at interpreter start (``sitecustomize``) by the daemon.
SITECUSTOMIZE = f'''
import os
import sys
from pathlib import Path

MARKER = os.environ.get("{BOUND_ENV}")
if MARKER and sys.argv[1:2] == ["run"]:
    from ftbridge.daemon.runtime import pipeline
    from ftbridge.daemon.wire.messages import PoseSource, WrenchSample
    from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED

    NO_FLAGS = frozenset()
    ran = []

    def bounded_process(self, stamped):
        if not ran:  # the proof that the replacement, not the daemon's own path, ran
            Path(MARKER).touch()
            ran.append(True)
        if self._encode_wrench is None or self._encoded_sink is None:
            raise RuntimeError("the bounded daemon needs the compiled core and protobuf")
        seq = self._seq
        self._seq = seq + 1
        self.counters.processed += 1
        t_ns = stamped.host_ns
        data = self._encode_wrench(
            seq, t_ns, t_ns + self._utc_offset_ns, "sensor", stamped.payload.wrench,
            PoseSource.TRACKER, NO_FLAGS, stamped.sequence, 0, (), (), "",
        )
        if data is not None:
            self._encoded_sink.put_protobuf(TOPIC_WRENCH_COMPENSATED, WrenchSample, data)
            self.counters.published += 1

    pipeline.Pipeline._process = bounded_process
    pipeline.Pipeline._compiled_step = lambda self: None  # else the twin runs, not _process
'''


def _run(mode_name: str, duration_s: float, site: Path, bounded: bool) -> dict[str, Any]:
    """One end-to-end run of the daemon or (``bounded``) the bounded daemon, whose
    ``sitecustomize`` is in ``site``; raises if the replacement did not act as asked."""
    with tempfile.TemporaryDirectory(prefix=f"ftbridge-bound-{mode_name}-") as work:
        marker = Path(work, "bounded")
        environment = dict(os.environ)
        environment.pop(BOUND_ENV, None)
        if bounded:
            environment[BOUND_ENV] = str(marker)
            environment["PYTHONPATH"] = os.pathsep.join(
                [str(site), *filter(None, [os.environ.get("PYTHONPATH")])]
            )
        got = run_mode(MODES[mode_name], duration_s, Path(work), False, environment)
        if marker.exists() != bounded:
            raise RuntimeError(
                f"{mode_name}: the {'bounded ' if bounded else ''}daemon ran "
                f"{'without' if bounded else 'with'} the replacement of Pipeline._process"
            )
        return got


def measure(pairs: int, duration_s: float, modes: list[str]) -> dict[str, Any]:
    """Per mode, ``pairs`` pairs of the daemon and the bounded daemon, each pair followed
    by the bare forwarder: every run's CPU, threads, drops and latency, and the medians."""
    refused = fifo_refused()
    if refused is not None:
        raise SystemExit(f"process_bound: SCHED_FIFO refused ({refused}); the goals are fifo")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="ftbridge-bound-site-") as folder:
        site = Path(folder)
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
        for name in modes:
            runs: list[dict[str, Any]] = []
            for pair in range(pairs):
                row: dict[str, Any] = {}
                for bounded in (False, True) if pair % 2 == 0 else (True, False):
                    variant = "bounded" if bounded else "daemon"
                    print(f"{name} pair {pair + 1}: {variant} ...", file=sys.stderr, flush=True)
                    got = _run(name, duration_s, site, bounded)
                    row[variant] = {
                        key: got[key]
                        for key in ("cpu_pct", "cpu_pct_daemon_threads", "dropped", "latency_ms")
                    }
                floor = run_floor(MODES[name], duration_s)
                row["floor_cpu_pct"] = floor["floor_cpu_pct"]
                row["floor_complete"] = floor["floor_complete"]
                runs.append(row)
                print(f"{name} pair {pair + 1}: {json.dumps(_brief(row))}", file=sys.stderr)
            results[name] = {"runs": runs, "medians": _medians(runs)}
    return results


def _brief(row: dict[str, Any]) -> dict[str, float]:
    return {
        "daemon": round(row["daemon"]["cpu_pct"], 1),
        "bounded": round(row["bounded"]["cpu_pct"], 1),
        "floor": round(row["floor_cpu_pct"], 1),
    }


def _median(values: list[float]) -> float:
    """The median of the finite ``values`` (NaN when there is none)."""
    finite = [v for v in values if math.isfinite(v)]
    return statistics.median(finite) if finite else math.nan


def _medians(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Medians over the pairs: each CPU, and each daemon's CPU over the floor of its pair
    (a pair whose forwarder fell behind, below ``e2e_bench.FLOOR_COMPLETE`` of the records, gives no
    ratio: ``pairs_with_a_ratio`` counts those that do)."""
    complete = [r for r in runs if r["floor_complete"]]
    return {
        "daemon_cpu_pct": _median([r["daemon"]["cpu_pct"] for r in runs]),
        "bounded_cpu_pct": _median([r["bounded"]["cpu_pct"] for r in runs]),
        "floor_cpu_pct": _median([r["floor_cpu_pct"] for r in runs]),
        "pairs_with_a_ratio": len(complete),
        "daemon_x_floor": _median([r["daemon"]["cpu_pct"] / r["floor_cpu_pct"] for r in complete]),
        "bounded_x_floor": _median(
            [r["bounded"]["cpu_pct"] / r["floor_cpu_pct"] for r in complete]
        ),
    }


def main() -> int:
    """Measure, print the medians, and write every run with ``--json``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    parser.add_argument("--modes", default="1000,7000")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    modes = args.modes.split(",")
    for name in modes:
        if name not in ("1000", "7000"):
            parser.error(f"mode {name!r}: 1000 or 7000 (the goals' modes)")
    results = measure(args.pairs, args.duration, modes)
    for name, r in results.items():
        m = r["medians"]
        print(
            f"{name} Hz, medians of {args.pairs} pairs: daemon {m['daemon_cpu_pct']:.1f} %, "
            f"bounded {m['bounded_cpu_pct']:.1f} %, floor {m['floor_cpu_pct']:.1f} %; "
            f"x floor ({m['pairs_with_a_ratio']} pairs): daemon {m['daemon_x_floor']:.2f}, "
            f"bounded {m['bounded_x_floor']:.2f}"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
