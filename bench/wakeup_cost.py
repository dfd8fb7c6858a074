"""CPU time one wake-up costs a consumer thread: the hand-off between a driver's receive
thread and the pipeline.

A producer thread puts one item into a :class:`~ftbridge.drivers.base.SampleQueue` (the
drivers' queue) every millisecond, as a 1000 Hz sensor does; the consumer waits for each
with ``get`` and its CPU time (``time.thread_time``) per item is the cost of being woken,
taking the item and going back to sleep -- the floor under the pipeline's CPU per sample
at 1000 Hz.

Usage: ``python bench/wakeup_cost.py [--items N]``
"""

from __future__ import annotations

import argparse
import threading
import time

from ftbridge.drivers.base import SampleQueue


def consumer_cpu_per_wake_us(items: int) -> float:
    queue: SampleQueue[int] = SampleQueue(4096)

    def produce() -> None:
        for i in range(items):
            queue.put_many([i])
            time.sleep(0.001)

    producer = threading.Thread(target=produce)
    producer.start()
    cpu0, got = time.thread_time(), 0
    while got < items:
        if queue.get(0.05) is not None:
            got += 1
    cpu_s = time.thread_time() - cpu0
    producer.join()
    return cpu_s / items * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--items", type=int, default=3000)
    args = parser.parse_args()
    print(f"consumer CPU per wake-up: {consumer_cpu_per_wake_us(args.items):.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
