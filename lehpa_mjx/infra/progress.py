"""Progress of the long jitted programs (the sweep, passive mode, the benchmark).

One jitted call gives no sign of life until it ends, so a long rollout runs as a
chain of equal chunks of one compiled program: a phase line while it compiles,
then a bar (units done, rate, ETA) that moves after each chunk. The chunks run
the same operations in the same order as one long scan, so results are unchanged.
"""

import sys
import time
from typing import Optional

import jax
import numpy as np
import tqdm

from lehpa_mjx.infra import compile_cache


def bar(total: int, desc: str, unit: str, enabled: bool = True) -> tqdm.tqdm:
    """The project's progress bar, on stderr (stdout carries the results)."""
    return tqdm.tqdm(
        total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True, file=sys.stderr, leave=False
    )


def compile_with_phase_line(fn, *args, what: str, enabled: bool = True, cache_key: Optional[str] = None):
    """`jax.jit(fn)` compiled for `args`, announced ("compiling <what>...") and timed;
    `cache_key`: its traced program is kept under that key (compile_cache.trace)."""
    start = time.time()
    if enabled:  # tqdm.write keeps an open bar intact
        tqdm.tqdm.write(f"compiling {what}...", file=sys.stderr)
    compiled = compile_cache.trace(fn, *args, name="chunked", key=cache_key).compile()
    if enabled:
        tqdm.tqdm.write(f"compiled {what} in {time.time() - start:.1f} s", file=sys.stderr)
    return compiled


def run_chunked(
    advance,
    state,
    total: int,
    chunk: int,
    *,
    what: str,
    unit: str,
    label: str = "",
    axis: int = 0,
    enabled: bool = True,
    cache_key: Optional[str] = None,
):
    """Calls `advance(state) -> (state, out)` (jittable; `chunk` units each) until
    `total` units are done; returns (final state, the outs joined along `axis` and cut
    to `total`, as host arrays). `what` names it in the phase lines, `label` (default
    `what`) on the bar. The last chunk may run past `total`: its tail is
    dropped, so `advance` must tolerate the extra units. `cache_key`: see
    compile_with_phase_line."""
    if total < 1 or chunk < 1:
        raise ValueError(f"run_chunked: total={total} and chunk={chunk} must be >= 1")
    compiled = compile_with_phase_line(advance, state, what=what, enabled=enabled, cache_key=cache_key)
    outs = []
    with bar(total, label or what, unit, enabled) as progress:
        for done in range(0, total, chunk):
            state, out = compiled(state)
            outs.append(jax.tree.map(np.asarray, out))  # waits for the chunk: the bar shows work done
            progress.update(min(chunk, total - done))
    cut = (slice(None),) * axis + (slice(0, total),)
    return state, jax.tree.map(lambda *parts: np.concatenate(parts, axis=axis)[cut], *outs)
