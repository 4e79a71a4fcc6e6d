"""TensorBoard scalars beside a run's log.csv, written with tensorboardX: watch a run live.

  make tensorboard RUN=runs/<name>      (or: tensorboard --logdir runs/<name>)

The training loop (lehpa_mjx.training) hands its log and curve rows to one
`ScalarLog`: every finite number of a row becomes the scalar `<group>/<column>`
(with `/seed<k>`, one curve per seed) at the row's env step, under the
CSV's column names, but `global_ratio` is `lambda_star` (Eq. (9)).
"""

import math
import pathlib
import struct
from typing import Any, Mapping, Optional

from lehpa_mjx.infra import background

# Columns that are a step or a clock, not a curve.
STEP_COLUMNS = ("seed", "env_steps", "iteration", "grad_updates", "wall_clock_s", "wall_time_s")
RENAMED = {"global_ratio": "lambda_star"}


class ScalarLog:
    """A tensorboardX SummaryWriter on `run_dir` (its event files beside log.csv), made in
    the background once the future `after` (if any) is done: tensorboardX's import takes
    seconds where it imports an installed torch (docs/performance.md), which a run's start
    has no use for. Scalars written before it exists wait in
    a queue."""

    def __init__(self, run_dir, flush_secs: int = 10, after=None):
        def make_writer():
            import tensorboardX

            return tensorboardX.SummaryWriter(logdir=str(run_dir), flush_secs=flush_secs)

        self.ready = background.in_background(background.after(after, make_writer))  # a future of the writer
        self._queued: list[tuple[str, float, int]] = []

    def write(self, group: str, row: Mapping[str, Any], step: int, seed: Optional[int] = None) -> None:
        """Every finite int, float or bool of `row` (STEP_COLUMNS aside) at env step `step`."""
        suffix = "" if seed is None else f"/seed{seed}"
        for key, value in row.items():
            if key in STEP_COLUMNS or isinstance(value, str):
                continue
            try:
                value = float(value)
            except (TypeError, ValueError):
                continue
            if math.isfinite(value):
                self._queued.append((f"{group}/{RENAMED.get(key, key)}{suffix}", value, int(step)))
        if self.ready.done():
            self._flush_queue()

    def _flush_queue(self):
        writer = self.ready.result()
        for tag, value, step in self._queued:
            writer.add_scalar(tag, value, step)
        self._queued.clear()
        return writer

    def close(self) -> None:
        self._flush_queue().close()


def read_scalars(run_dir) -> dict:
    """{tag: [(step, value), ...]} of every event file in `run_dir` (TFRecord framing:
    length, its CRC, an Event proto, its CRC), in file and write order."""
    from tensorboardX.proto import event_pb2

    out: dict = {}
    for path in sorted(pathlib.Path(run_dir).glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + length])
            pos += 12 + length + 4
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out
