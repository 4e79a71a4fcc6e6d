"""What every benchmark shares: the device named, and a call timed as the median of repeats
(block_until_ready, after a first call that compiles)."""

import os
import statistics
import time

import jax

from lehpa_mjx.export import latency


def device_description() -> str:
    d = jax.devices()[0]
    return (
        f"{d.platform}:{d.device_kind}" if d.platform == "gpu" else f"cpu: {latency.cpu_name()}, {os.cpu_count()} cores"
    )


def median_time(fn, repeats: int, after_each=lambda: None) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
        after_each()  # outside the timed region
    return statistics.median(times)
