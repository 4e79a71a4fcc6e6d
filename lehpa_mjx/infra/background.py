"""Work in daemon threads that the main thread only waits on (XLA compiles, evaluations).

The main thread stays free for Ctrl-C, where inside an XLA compile it would wait for
the compile to end; XLA compiles release the GIL, so several run side by side. The
threads still running are known (`running`), so that an error can end the process
without waiting for them (lehpa_mjx.infra.cli.run).
"""

import concurrent.futures
import threading

_RUNNING: set = set()  # the threads of in_background still running


def running() -> set:
    """The threads of `in_background` running now."""
    return set(_RUNNING)


def started_since(earlier: set) -> bool:
    """A thread of `in_background` that is not in `earlier` (a `running()`) still runs."""
    return any(t.is_alive() for t in running() - earlier)


def in_background(fn, *args, **kwargs):
    """fn(*args, **kwargs) in a daemon thread; returns its concurrent.futures.Future (a
    pool's worker thread would be joined at exit)."""
    future: concurrent.futures.Future = concurrent.futures.Future()

    def work():
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as err:  # handed to whoever waits on the result
            future.set_exception(err)
        finally:
            _RUNNING.discard(threading.current_thread())

    thread = threading.Thread(target=work, daemon=True)
    _RUNNING.add(thread)
    thread.start()
    return future


def after(first, fn):
    """fn, to run once the future `first` (if any) is done, whatever its outcome (its own
    waiter sees that): `in_background(after(f, fn))` starts fn when f is done."""

    def run():
        if first is not None:
            concurrent.futures.wait([first])
        return fn()

    return run
