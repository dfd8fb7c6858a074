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
:mod:`e2e_bench`; CPU is the share of one core over the whole run.

The bounded daemon is the installed package with that one method replaced when the process
starts: a ``sitecustomize`` module in a temporary directory put first on ``PYTHONPATH``,
active only in ``ftbridge run`` and only when ``FTBRIDGE_BENCH_BOUND`` is set. Its
outputs are not the daemon's (no compensation, no flags); only its CPU is used.

Usage::

    python bench/process_bound.py [--pairs 3] [--duration 20] [--modes 1000,7000] [--json P]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from e2e_bench import FLOOR_COMPLETE, MODES, fifo_refused, run_floor, run_mode

#: The environment variable that makes ``ftbridge run`` the bounded daemon.
BOUND_ENV = "FTBRIDGE_BENCH_BOUND"

#: The replacement, imported at interpreter start (``sitecustomize``) of every process with
#: the directory on its path; it acts only in ``ftbridge run`` with BOUND_ENV set.
SITECUSTOMIZE = f'''
import os
import sys

if os.environ.get("{BOUND_ENV}") and sys.argv[1:2] == ["run"]:
    from ftbridge.daemon.runtime import pipeline
    from ftbridge.daemon.wire.messages import PoseSource, WrenchSample
    from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED

    NO_FLAGS = frozenset()

    def bounded_process(self, stamped):
        if self._encode_wrench is None or self._encoded_sink is None:
            raise RuntimeError("the bounded daemon needs the compiled core and protobuf")
        seq = self._seq
        self._seq = seq + 1
        self.counters.processed += 1
        self.counters.published += 1
        t_ns = stamped.host_ns
        data = self._encode_wrench(
            seq, t_ns, t_ns + self._utc_offset_ns, "sensor", stamped.payload.wrench,
            PoseSource.TRACKER, NO_FLAGS, stamped.sequence, 0, (), (), "",
        )
        self._encoded_sink.put_protobuf(TOPIC_WRENCH_COMPENSATED, WrenchSample, data)

    pipeline.Pipeline._process = bounded_process
    sys.stderr.write("bounded daemon: Pipeline._process only encodes and puts\\n")
'''


def _run(mode_name: str, duration_s: float, bounded: bool) -> dict[str, Any]:
    """One end-to-end run of the daemon or the bounded daemon."""
    if bounded:
        os.environ[BOUND_ENV] = "1"
    else:
        os.environ.pop(BOUND_ENV, None)
    try:
        with tempfile.TemporaryDirectory(prefix=f"ftbridge-bound-{mode_name}-") as work:
            return run_mode(MODES[mode_name], duration_s, Path(work), False)
    finally:
        os.environ.pop(BOUND_ENV, None)


def measure(pairs: int, duration_s: float, modes: list[str]) -> dict[str, Any]:
    """Per mode, the daemon, the bounded daemon and the floor, ``pairs`` times each."""
    refused = fifo_refused()
    if refused is not None:
        raise SystemExit(f"process_bound: SCHED_FIFO refused ({refused}); the goals are fifo")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="ftbridge-bound-site-") as site:
        Path(site, "sitecustomize.py").write_text(SITECUSTOMIZE)
        os.environ["PYTHONPATH"] = os.pathsep.join(
            [site, *filter(None, [os.environ.get("PYTHONPATH")])]
        )
        for name in modes:
            runs: list[dict[str, Any]] = []
            for pair in range(pairs):
                row: dict[str, Any] = {}
                for variant, bounded in (("daemon", False), ("bounded", True)):
                    print(f"{name} pair {pair + 1}: {variant} ...", file=sys.stderr, flush=True)
                    got = _run(name, duration_s, bounded)
                    row[variant] = {k: got[k] for k in ("cpu_pct", "dropped", "latency_ms")}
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


def _medians(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Medians over the pairs: each CPU, and each daemon's CPU over the floor of its pair
    (pairs whose forwarder fell behind, below ``FLOOR_COMPLETE`` of the records, give none)."""
    complete = [r for r in runs if r["floor_complete"]]
    out = {
        "daemon_cpu_pct": statistics.median(r["daemon"]["cpu_pct"] for r in runs),
        "bounded_cpu_pct": statistics.median(r["bounded"]["cpu_pct"] for r in runs),
        "floor_cpu_pct": statistics.median(r["floor_cpu_pct"] for r in runs),
        "floor_complete_share": FLOOR_COMPLETE,
    }
    if complete:
        out["daemon_x_floor"] = statistics.median(
            r["daemon"]["cpu_pct"] / r["floor_cpu_pct"] for r in complete
        )
        out["bounded_x_floor"] = statistics.median(
            r["bounded"]["cpu_pct"] / r["floor_cpu_pct"] for r in complete
        )
    return out


def main() -> int:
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
            f"bounded {m['bounded_cpu_pct']:.1f} %, floor {m['floor_cpu_pct']:.1f} %"
            + (
                f"; x floor: daemon {m['daemon_x_floor']:.2f}, bounded {m['bounded_x_floor']:.2f}"
                if "daemon_x_floor" in m
                else ""
            )
        )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
