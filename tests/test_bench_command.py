"""``ftbridge bench``: finds the repository's benchmark runner or says what to do; the
``/proc`` readers the end-to-end benchmark samples the daemon with."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import pytest
from sim_process import FTBRIDGE

from ftbridge.daemon.demo.bench_command import BenchOptions, bench_command_line
from ftbridge.errors import ConfigError

REPOSITORY = Path(__file__).resolve().parent.parent


def test_the_command_line_of_the_runner(tmp_path: Path) -> None:
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "run_all.py").write_text("")
    runner = str(tmp_path / "bench" / "run_all.py")
    assert bench_command_line(BenchOptions(tmp_path)) == [sys.executable, runner]
    assert bench_command_line(BenchOptions(tmp_path, full=True))[2:] == ["--full"]
    assert bench_command_line(BenchOptions(tmp_path, 12.5))[2:] == ["--e2e-duration", "12.5"]
    with pytest.raises(ConfigError, match="--duration"):
        bench_command_line(BenchOptions(tmp_path, 0.5))


def test_outside_the_repository_it_says_where_to_run_it(tmp_path: Path) -> None:
    result = subprocess.run(
        [FTBRIDGE, "bench", "--repository", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 1
    assert "bench/run_all.py" in result.stderr
    assert "repository root" in result.stderr


def load_proc_stats() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "proc_stats", REPOSITORY / "bench" / "proc_stats.py"
    )
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_cpu_ticks_are_read_past_a_process_name_with_spaces_and_parentheses() -> None:
    proc_stats = load_proc_stats()
    # pid (comm) state ppid pgrp session tty tpgid flags minflt cminflt majflt cmajflt utime stime
    line = "42 (a (b) c) S 1 42 42 0 -1 4194560 100 0 0 0 17 5 0 0 20 0 3 0"
    assert proc_stats.cpu_ticks(line) == 22


def test_this_process_has_cpu_time_memory_and_threads() -> None:
    proc_stats = load_proc_stats()
    pid = os.getpid()
    process_before = proc_stats.process_cpu_ticks(pid)
    threads_before = sum(proc_stats.thread_cpu_ticks(pid).values())
    # 0.1 s of this process's own CPU time (not wall time): 10 ticks at USER_HZ = 100.
    until = time.process_time() + 0.1
    while time.process_time() < until:
        pass
    assert proc_stats.process_cpu_ticks(pid) >= process_before + 5
    assert sum(proc_stats.thread_cpu_ticks(pid).values()) >= threads_before + 5
    assert proc_stats.rss_mb(pid) > 1.0
    busy, total = proc_stats.machine_busy_ticks()
    assert 0 <= busy <= total
    # the first line of /proc/stat: user nice system idle iowait irq softirq steal ...
    assert proc_stats.steal_ticks("cpu  1519180 0 286530 2071719 2985 0 47556 72389 0 0") == 72389


def test_the_share_over_the_run_is_the_cpu_time_between_the_first_and_last_sample() -> None:
    proc_stats = load_proc_stats()
    period_s = 0.05
    sampler = proc_stats.CpuSampler({"me": os.getpid()}, period_s=period_s)
    wall_0, cpu_0 = time.monotonic(), time.process_time()
    sampler.start()
    until = time.process_time() + 0.3  # CPU time, whatever the machine's load
    while time.process_time() < until:
        pass
    # idle for longer than it was busy: the share of the last interval, or a median over
    # the intervals, would fall below the lower bound
    time.sleep(12 * period_s)
    sampler.stop()
    wall_1, cpu_1 = time.monotonic(), time.process_time()
    window_s = sampler.window_s
    in_window_s = sampler.mean_pct["me"] / 100.0 * window_s
    tick_s = 1.0 / proc_stats.CLK_TCK
    cpu_s, outside_s = cpu_1 - cpu_0, (wall_1 - wall_0) - window_s
    assert 0.0 < window_s <= wall_1 - wall_0
    # The CPU time in the window (whole ticks at either end of it) is at most what the
    # process used in all, and at least that less what its two threads could use outside.
    assert in_window_s <= cpu_s + 2 * tick_s
    assert in_window_s >= cpu_s - 2 * outside_s - 2 * tick_s
    assert len(sampler.cpu_pct["me"]) >= 2
    assert len(sampler.steal_pct) == len(sampler.machine_pct) >= 2


def test_the_machine_busy_share_sees_a_load_on_the_millisecond_grid() -> None:
    # The benchmarks' 1000 Hz streams wake on the millisecond: the tick-sampled buckets of
    # /proc/stat can miss such a load entirely. The busy share may hold other processes'
    # work too, never less than this process's own.
    proc_stats = load_proc_stats()
    busy_0, total_0 = proc_stats.machine_busy_ticks()
    cpu_0 = time.process_time()
    next_ns = (time.monotonic_ns() // 1_000_000 + 1) * 1_000_000
    for _ in range(500):  # 0.3 ms of work each millisecond, for about half a second
        time.sleep(max(0, next_ns - time.monotonic_ns()) / 1e9)
        until = time.perf_counter() + 0.0003
        while time.perf_counter() < until:
            pass
        next_ns += 1_000_000
    busy_1, total_1 = proc_stats.machine_busy_ticks()
    own_ticks = (time.process_time() - cpu_0) * proc_stats.CLK_TCK
    # the idle time is read in whole ticks: one at either end
    assert busy_1 - busy_0 >= own_ticks - 2
    assert busy_1 - busy_0 <= total_1 - total_0
