"""When each stage of a run happened, in seconds since its process started.

A training run's `timeline.json` (lehpa_mjx.training) lists, in order: the start-up
(`mark_startup`: the package imported, the device up; then the environment built), the
run's clock starting, each program's compile finishing
(in background threads: the init beside the training chunk; the sweeps beside it on an
accelerator, after it on the CPU), the first training chunk, every evaluation and the
files written, or a stop before them ("stopped (KeyboardInterrupt)"). Issue 16 times the paper's
result "compile included, cold" from the process start, which the run's own clock
(curve.csv, log.csv) starts after.
"""

import json
import os
import pathlib
import threading
import time

_IMPORTED = time.perf_counter()  # the fallback origin where /proc is not there
_STARTUP: list[dict] = []  # marks from before a run's Timeline exists (`mark_startup`)


def process_age_s() -> float:
    """Seconds since this process started: from /proc on Linux (its start time in clock
    ticks since boot, against the boot-time clock), else since this module was imported."""
    try:
        stat = pathlib.Path("/proc/self/stat").read_text()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])  # field 22, starttime
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return time.perf_counter() - _IMPORTED


def mark_startup(what: str) -> None:
    """A start-up event of this process (before any run), in every Timeline made after it."""
    _STARTUP.append({"s": round(process_age_s(), 3), "event": what})


class Timeline:
    """Events as (what, seconds since the process started), thread-safe: compiles finish
    in background threads. `startup`: begin with the process's `mark_startup` events."""

    def __init__(self, startup: bool = False):
        self._events: list[dict] = list(_STARTUP) if startup else []
        self._lock = threading.Lock()

    def mark(self, what: str, **details) -> None:
        event = {"s": round(process_age_s(), 3), "event": what, **details}
        with self._lock:
            self._events.append(event)

    def mark_when_done(self, future, what: str) -> None:
        """A mark when `future` (concurrent.futures) completes, failed ones included."""
        future.add_done_callback(lambda f: self.mark(what if f.exception() is None else f"{what} (failed)"))

    @property
    def events(self) -> list[dict]:
        with self._lock:
            return sorted(self._events, key=lambda e: e["s"])

    def write(self, path: pathlib.Path) -> None:
        record = {"clock": "seconds since the process started (/proc/self/stat)", "events": self.events}
        pathlib.Path(path).write_text(json.dumps(record, indent=1) + "\n")
