"""Every benchmark, one after the other: ``bench/results.json`` and ``bench/RESULTS.md``.

What ``make bench`` and ``ftbridge bench`` run (from the repository root):

1. ``e2e_bench``: the daemon end to end at Net F/T 1000 Hz and 7000 Hz (real-time and
   buffered RDT), three processes; the accuracy figures come from the 1000 Hz run;
2. ``estimator_bench``: per-sample cost of sync + compensation + filter against filterpy
   and scipy, on the same data; ``pipeline_cost``: the daemon's whole per-sample Python
   path without sockets, back to back and after a 1 ms sleep;
3. ``scaling_bench``: identification, hand-eye (and ``analyze`` when present) against the
   data size;
4. ``messages_bench``: building, encoding and decoding a wrench sample with the generated
   protobuf classes, against the dataclass mirror they replaced when git can show it;
5. ``demo_load``: ``ftbridge demo --headless`` with a subscriber of the three wrench topics,
   the CPU its processes take (the whole program with ``--full``, its last 90 s without).

The default settings keep the whole run to about 7 minutes on a 2-core machine:
``--e2e-duration 20`` s per mode (60 s is the issue's full setting: ``--full``). The
settings used are written into ``results.json`` under ``settings``, with the machine's
load, because the machines this runs on are shared.

Usage::

    python bench/run_all.py [--e2e-duration S | --full] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import operator
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import demo_load
import e2e_bench
import estimator_bench
import messages_bench
import pipeline_cost
import scaling_bench
import zenoh

from ftbridge.daemon.lifeline import die_with_parent

#: The issue's targets, checked (not asserted) in the table.
TARGETS = {
    "7000 Hz: zero drops": "e2e.7000.dropped == 0 and e2e.7000_buffered.dropped == 0",
    "1000 Hz: p99 latency < 1 ms": "e2e.1000.latency_ms.p99 < 1",
    "1000 Hz: daemon CPU <= 2x the bare forwarder's (same run)": "e2e.1000.cpu_x_floor <= 2",
    "1000 Hz: p99.9 latency < 5 ms": "e2e.1000.latency_ms.p999 < 5",
    "7000 Hz: daemon CPU <= 50 % of a core": "e2e.7000.cpu_pct <= 50",
    "estimator >= 10x cheaper than filterpy + scipy": "estimator.speedup_vs_filterpy >= 10",
    "demo with a subscriber of the three wrench topics: at most 1.5 cores (half the second "
    "core idle)": f"demo.tree_pct_of_a_core.mean <= {demo_load.GOAL_TREE_PCT:g}",
}

#: The demo's (start, duration, warm-up) in scenario seconds: the whole program, and its
#: last 90 s (the identification's solve and the free rotation).
DEMO_FULL = (0.0, 160.0, 8.0)
DEMO_QUICK = (69.0, 90.0, 8.0)


def _estimator(samples: int) -> dict[str, Any]:
    config = estimator_bench.BenchConfig(
        samples=samples, repeats=3, batch=50, seed=0, json_path=None
    )
    result = estimator_bench.run_benchmark(config)
    print(estimator_bench.report(result), file=sys.stderr, flush=True)
    ratio = result.ratios["sync + compensator + filter (steady-state)"]
    return {
        "speedup_vs_filterpy": ratio,
        "speedup_what": "reference (scipy Slerp + Rotation + filterpy x6) / ours (PoseSynchroniser"
        " + GravityCompensator + steady-state WrenchKalmanFilter), medians, same run",
        "ratios": result.ratios,
        "per_sample_us": {t.name: {"median": t.median_us, "p99": t.p99_us} for t in result.timings},
        "max_abs_difference_sync": result.max_abs_difference_sync,
        "samples": samples,
        "repeats": config.repeats,
    }


def _value(results: dict[str, Any], path: str) -> Any:
    value: Any = results
    for key in path.split("."):
        value = value[key]
    return value


#: The comparisons a TARGETS clause may use.
_COMPARISONS = {
    "<": operator.lt,
    "<=": operator.le,
    ">=": operator.ge,
    "==": operator.eq,
}


def _met(results: dict[str, Any], expression: str) -> bool:
    """Evaluate one TARGETS line: ``a.b.c OP number`` clauses joined by ``and``; a value
    the run did not produce (a mode not run, a floor that fell behind) is not met."""
    met = True
    for clause in expression.split(" and "):
        path, op, number = clause.split()
        try:
            value = float(_value(results, path))
        except KeyError:
            return False
        met &= _COMPARISONS[op](value, float(number))
    return met


def _messages(batch: int, repetitions: int) -> dict[str, Any]:
    try:
        return messages_bench.run(batch, repetitions, messages_bench.MIRROR_REVISION)
    except (OSError, subprocess.CalledProcessError):  # no git, or a clone without history
        return messages_bench.run(batch, repetitions, None)


def _messages_lines(m: dict[str, Any] | None) -> list[str]:
    if m is None:
        return []
    base = m["baseline"]
    against = f"the mirror at {m['mirror_from']}" if base == "mirror" else "`ftbridge`"
    lines = [
        "## Message classes (`bench/messages_bench.py`)",
        "",
        f"A `WrenchSample` built as the pipeline builds it, over {m['batch']} messages;"
        f" median over {m['repetitions']} repetitions of the ratio to {against} in the same"
        f" repetition (protobuf {m['backend']}); CPU time of this thread:",
        "",
        f"| case | variant | ratio to {base} | median (us) |",
        "|---|---|---|---|",
    ]
    for case, variants in m["cases"].items():
        lines += [
            f"| {case} | {n} | {v['ratio']:.2f} | {v['us']:.2f} |" for n, v in variants.items()
        ]
    code = ", ".join(f"{name} {n}" for name, n in m["code_lines"].items())
    return [*lines, "", f"Code lines (no blanks, comments, docstrings): {code}.", ""]


def markdown(results: dict[str, Any]) -> str:
    """The results as the tables of ``bench/RESULTS.md``."""
    s = results["settings"]
    lines = [
        "# Benchmark results",
        "",
        f"Measured {s['finished_utc']} with `{s['command']}` on {s['machine']} "
        f"({s['cpus']} CPUs, Python {s['python']} at {s['python_executable']}), "
        f"in {s['wall_s']:.0f} s. The machine was "
        f"shared with other work: its busy share of all cores during the end-to-end runs "
        f"(median of 1 s) was {s['machine_busy_pct']}; of it the host took "
        f"{s.get('machine_steal_pct') or 'an amount not recorded'} as steal "
        f"(the mean over each mode's run). "
        f"End-to-end runs lasted {s['e2e_duration_s']:g} s per mode "
        f"({'the full setting' if s['e2e_duration_s'] >= 60 else 'the full setting is 60 s'}).",
        "",
        "## Daemon end to end (sim, run and a subscriber: three processes)",
        "",
        "Scheduler: *fifo* is how the systemd unit runs the daemon (`[realtime] priority = 30`,"
        " SCHED_FIFO), with the subscriber at 20 and the sim at 10 (`chrt`); *normal* runs all"
        " three under the normal scheduler. Sim skipped: records due in the counted window"
        " that the sim itself never sent (it fell behind).",
        "",
        "| mode | scheduler | sent | received | dropped | sim skipped "
        "| latency p50 / p99 / p99.9 / max (ms) "
        "| daemon CPU (% of a core, over the run) | bare forwarder CPU (%, x) "
        "| daemon RSS (MB, max) | sim CPU (%) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["e2e"].items():
        lat = r["latency_ms"]
        scheduler = "fifo" if r.get("realtime") else "normal"
        lines.append(
            f"| {name} | {scheduler} | {r['sent']} | {r['received']} | {r['dropped']} | "
            f"{r.get('sim_skipped', '?')} | "
            f"{lat['p50']:.3f} / {lat['p99']:.3f} / {lat['p999']:.3f} / {lat['max']:.3f} | "
            f"{r['cpu_pct']:.1f} | "
            + (
                f"{r['floor_cpu_pct']:.1f} ({r['cpu_x_floor']:.1f} x) | "
                if "cpu_x_floor" in r
                else f"{r['floor_cpu_pct']:.1f} (fell behind: no ratio) | "
                if "floor_cpu_pct" in r
                else "- | "
            )
            + f"{r['rss_mb']:.0f} | "
            f"{r['cpu_pct_sim'].get('median', float('nan')):.1f} |"
        )
    lines.append("")
    for name, r in results["e2e"].items():
        counters = r["daemon_netft_counters"]
        late = re.search(r"late_records=(\d+)", r["emulator"])
        lines.append(
            f"- {name}, over each process's whole run (not only the counted window): the "
            f"daemon's driver saw {counters['gaps']} sequence gaps (records it never got, "
            f"the sim's late ones included: the sim skipped "
            f"{late.group(1) if late else '?'} records it was too late to send, "
            f"{r.get('sim_skipped', '?')} of them in the counted window) and dropped "
            f"{counters['dropped']} from its full queue (its pipeline fell behind)."
        )
    a = results["accuracy"]
    e = results["estimator"]
    sc = results["scaling"]
    if sc.get("analyze_exponent") is not None:
        times = sc["analyze_s"]
        analyze = (
            f"`ftbridge analyze` on the same sessions took {min(times.values()):.2f} to "
            f"{max(times.values()):.2f} s from {min(times, key=int)} to {max(times, key=int)} "
            f"F/T samples: exponent {sc['analyze_exponent']:.2f} over all sizes, "
            f"{sc['analyze_exponent_two_largest']:.2f} over the two largest"
        )
    else:
        analyze = f"`analyze`: not available: {sc['analyze']['reason']}"
    lines += [
        "",
        "## Accuracy beside the speed (1000 Hz run, paper scenario, free rotation)",
        "",
        "Compensated wrench against what an exact gravity compensator leaves of the true load,"
        " 50 ms window means, after the filter's first 3 s"
        f" ({a['windows']} windows; {a['stale_samples_left_out']} samples flagged pose_stale"
        f" and {a.get('samples_after_the_steady_rotation_left_out', 0)} from where the free"
        " rotation ramps down to a stop, left out):",
        "",
        "| force RMS (N) | force max (N) | torque RMS (N*m) | torque max (N*m) |",
        "|---|---|---|---|",
        f"| {a['force_rms']:.4f} | {a['force_max']:.4f} | {a['torque_rms']:.5f} | "
        f"{a['torque_max']:.5f} |",
        "",
        "## Estimator cost per sample (sync + compensation + filter)",
        "",
        "| per sample | median (us) | p99 (us) |",
        "|---|---|---|",
    ]
    for name, t in e["per_sample_us"].items():
        lines.append(f"| {name} | {t['median']:.2f} | {t['p99']:.2f} |")
    lines += [
        "",
        f"Speed-up against filterpy + scipy (medians, same run): "
        f"**{e['speedup_vs_filterpy']:.0f}x**; outputs agree to "
        f"{e['max_abs_difference_sync']:.1e}.",
        "",
        "## The daemon's per-sample Python path, without sockets (`bench/pipeline_cost.py`)",
        "",
        "Decode and accounting of one RDT datagram, the pipeline (clock, flags, two filters,"
        " pose sync, compensation) with one tracker sample, and the encoding of the"
        " compensated wrench; CPU time of this thread:",
        "",
        "| | median (us) | p90 (us) |",
        "|---|---|---|",
        *(
            f"| {name.replace('_', ' ')} | {c['median_us']:.1f} | {c['p90_us']:.1f} |"
            for name, c in results.get("pipeline_cost", {}).items()
        ),
        "",
        *_messages_lines(results.get("messages")),
        "## Scaling",
        "",
        "| what | sizes | times (s) | exponent (all sizes) | exponent (two largest) |",
        "|---|---|---|---|---|",
        f"| identify (F/T samples) | {', '.join(sc['identify_s'])} | "
        f"{', '.join(f'{v:.3f}' for v in sc['identify_s'].values())} | "
        f"{sc['identify_exponent']:.2f} | {sc['identify_exponent_two_largest']:.2f} |",
        f"| of which dwell windows + averaging (F/T samples) | {', '.join(sc['static_poses_s'])} | "
        f"{', '.join(f'{v:.3f}' for v in sc['static_poses_s'].values())} | "
        f"{sc['static_poses_exponent']:.2f} | {sc['static_poses_exponent_two_largest']:.2f} |",
        f"| hand-eye (poses) | {', '.join(sc['handeye_s'])} | "
        f"{', '.join(f'{v:.3f}' for v in sc['handeye_s'].values())} | "
        f"{sc['handeye_exponent']:.2f} | {sc['handeye_exponent_two_largest']:.2f} |",
        "",
        f"{analyze}.",
        "",
        *_demo_lines(results.get("demo")),
        "## Targets of the issue",
        "",
        "| target | met |",
        "|---|---|",
    ]
    lines += [f"| {name} | {'yes' if ok else 'no'} |" for name, ok in results["targets"].items()]
    return "\n".join(lines) + "\n"


def _demo_load(start_at_s: float, duration_s: float, warmup_s: float) -> dict[str, Any]:
    """``bench/demo_load.py``'s run, or what stopped it: it runs last, and a demo that fails
    must not take the other benchmarks' results with it (its goal is then not met)."""
    try:
        return demo_load.run(start_at_s, duration_s, warmup_s)
    except (demo_load.DemoRunError, OSError, subprocess.SubprocessError, zenoh.ZError) as err:
        return {"error": f"{type(err).__name__}: {err}"}


def _demo_lines(d: dict[str, Any] | None) -> list[str]:
    """The section of ``bench/demo_load.py``'s run (none in a run from before it was
    part of ``make bench``)."""
    if d is None:
        return []
    if "error" in d:
        return ["## The demo's load (`bench/demo_load.py`)", "", f"Not measured: {d['error']}", ""]
    steal = d.get("machine_steal_pct_all_cores", {}).get("mean")
    tree = d["tree_pct_of_a_core"]
    parts = ", ".join(f"{name} {pct:.1f} %" for name, pct in d["pct_of_a_core_by_process"].items())
    received = ", ".join(f"{topic} {count}" for topic, count in d["received"].items())
    return [
        "## The demo's load (`bench/demo_load.py`)",
        "",
        f"`ftbridge demo --headless` from scenario second {d['start_at_s']:g} for "
        f"{d['duration_s']:g} s, a subscriber of the three wrench topics in the benchmark's "
        f"process decoding each sample; the first {d['warmup_s']:g} s left out. The CPU of the"
        f" demo's processes together, share of one core over {d['seconds_sampled']} s: mean "
        f"**{tree['mean']:.1f} %** (goal at most {d['goal_tree_pct']:g} % of a core on "
        f"{d['cores']} cores), median {tree['median']:.1f} %, p90 {tree['p90']:.1f} %. Each "
        f"process over the run: {parts}. The machine's busy share: mean "
        f"{d['machine_busy_pct_of_a_core']['mean']:.1f} % of a core"
        + ("" if steal is None else f", the host's steal {steal:.1f} % of the cores")
        + f". Received: {received} "
        f"({d['undecodable']} undecodable).",
        "",
    ]


def main() -> int:
    die_with_parent()  # when `ftbridge bench` started this runner
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--e2e-duration", type=float, default=20.0, help="seconds per mode")
    parser.add_argument("--full", action="store_true", help="the issue's 60 s per mode")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    parser.add_argument("--estimator-samples", type=int, default=10_000)
    parser.add_argument(
        "--markdown-only", action="store_true", help="rewrite RESULTS.md from results.json"
    )
    args = parser.parse_args()
    if args.markdown_only:
        stored = json.loads((args.out / "results.json").read_text())
        (args.out / "RESULTS.md").write_text(markdown(stored))
        return 0
    duration = 60.0 if args.full else args.e2e_duration
    if duration < 3 * e2e_bench.EDGE_S:
        parser.error(f"--e2e-duration must be >= {3 * e2e_bench.EDGE_S} s")
    args.out.mkdir(parents=True, exist_ok=True)
    began = time.monotonic()
    e2e = e2e_bench.run(duration, list(e2e_bench.MODES))
    print("estimator ...", file=sys.stderr, flush=True)
    estimator = _estimator(args.estimator_samples)
    print("pipeline cost ...", file=sys.stderr, flush=True)
    cost = {
        "back_to_back": pipeline_cost.measure(10_000, 3),
        "after_1ms_sleep": pipeline_cost.measure(3_000, 1, gap_s=0.001),
    }
    print("messages ...", file=sys.stderr, flush=True)
    messages = _messages(500, 41)
    print("scaling ...", file=sys.stderr, flush=True)
    scaling = scaling_bench.run(1_000_000, 1000, repeats=2)
    print("demo load ...", file=sys.stderr, flush=True)
    demo = _demo_load(*DEMO_FULL if args.full else DEMO_QUICK)
    accuracy = e2e["1000"].pop("accuracy")
    busy = [r["machine_busy_pct_all_cores"].get("median") for r in e2e.values()]
    steal = [r["machine_steal_pct_all_cores"].get("mean") for r in e2e.values()]
    results: dict[str, Any] = {
        "e2e": e2e,
        "estimator": estimator,
        "pipeline_cost": cost,
        "messages": messages,
        "scaling": scaling,
        "accuracy": accuracy,
        "demo": demo,
        "settings": {
            "command": " ".join(["python", *sys.argv]),
            "e2e_duration_s": duration,
            "e2e_full_setting_s": 60.0,
            "finished_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "wall_s": time.monotonic() - began,
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            # The benchmarks' own interpreter, which runs the daemon and the sim too: the
            # CPU figures depend on how it was built (README, "Performance").
            "python_executable": os.path.realpath(sys.executable),
            "load_average_at_end": os.getloadavg(),
            "machine_busy_pct": ", ".join(
                f"{name}: {b:.0f} %" for name, b in zip(e2e, busy, strict=True) if b is not None
            ),
            "machine_steal_pct": ", ".join(
                f"{name}: {v:.1f} %" for name, v in zip(e2e, steal, strict=True) if v is not None
            ),
            "shared_machine": True,
        },
    }
    results["targets"] = {name: _met(results, expr) for name, expr in TARGETS.items()}
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    (args.out / "RESULTS.md").write_text(markdown(results))
    print(markdown(results))
    print(f"wrote {args.out / 'results.json'} and {args.out / 'RESULTS.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
