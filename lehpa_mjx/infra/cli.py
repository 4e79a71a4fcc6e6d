"""What every `python -m lehpa_mjx.<command>` shares: `--verbose`, and input errors as one line.

A wrong path, config or policy file is an `error: <message>` line on stderr and exit
code 2 (argparse's code for a bad command line); `--verbose` (or the environment
variable LEHPA_VERBOSE) prints the traceback first and lets the libraries' banners and
warnings through (lehpa_mjx.infra.runtime). Any other exception is a bug and keeps its
traceback. Imported by runtime before jax, so it imports nothing heavy. An error while
work started by `background.in_background` (an XLA compile) still runs ends the process
at once, after its message: the interpreter's normal shutdown would tear down a thread
inside XLA, which can crash it (a segmentation fault after the traceback).
"""

import contextlib
import os
import signal
import sys
import threading
import traceback
from typing import Callable, NoReturn, Optional, Sequence

from lehpa_mjx.infra import background

VERBOSE_FLAG = "--verbose"
VERBOSE_ENV_VAR = "LEHPA_VERBOSE"
INPUT_ERROR_EXIT_CODE = 2

# The user's input is wrong, not the code: a missing or misplaced path, an unwritable
# --out, a bad value. ValueError covers policy_numpy.PolicyFileError,
# td3.checkpoint.CheckpointError and the config classes' key and value errors.
INPUT_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError, PermissionError, ValueError)


def verbose_requested(argv: Optional[Sequence[str]] = None) -> bool:
    """LEHPA_VERBOSE is set, or --verbose is on the command line (argv, else sys.argv)."""
    if os.environ.get(VERBOSE_ENV_VAR):
        return True
    return VERBOSE_FLAG in (sys.argv[1:] if argv is None else argv)


def add_verbose(parser):
    """Adds --verbose to an argparse parser (read by `verbose_requested`, so `run` sees it)."""
    parser.add_argument(VERBOSE_FLAG, action="store_true", help="show library banners, warnings and full tracebacks")
    return parser


def run(main_fn: Callable[[Optional[Sequence[str]]], Optional[int]], argv: Optional[Sequence[str]] = None) -> int:
    """`main_fn(argv)`'s exit code (None is 0); an input error is one line and exit code 2.

    SystemExit and KeyboardInterrupt pass through untouched (argparse's errors; the
    commands that handle Ctrl-C themselves exit 130).
    """
    earlier = background.running()  # work of an earlier call in this process is not this one's
    try:
        code = main_fn(argv)
    except INPUT_ERRORS as err:
        if verbose_requested(argv):
            traceback.print_exc()
        print(f"error: {str(err) or type(err).__name__}", file=sys.stderr)
        if background.started_since(earlier):
            _exit_now(INPUT_ERROR_EXIT_CODE, _LEFT_RUNNING)
        return INPUT_ERROR_EXIT_CODE
    except Exception:
        if not background.started_since(earlier):
            raise
        traceback.print_exc()
        _exit_now(1, _LEFT_RUNNING)
    return 0 if code is None else code


_LEFT_RUNNING = "(exiting without waiting for the compiles still running in the background)"


def _exit_now(code: int, message: str) -> NoReturn:
    """`message` on stderr, then exit with `code` at once, without the interpreter's
    shutdown (module docstring)."""
    print(message, file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@contextlib.contextmanager
def interrupt_deferred(what: str):
    """Ctrl-C (SIGINT) inside the block is noted, not raised: the block (writing a run's
    results, a few seconds) finishes whole. Elsewhere than the main thread, a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def note(signum, frame):
        print(f"interrupted while {what}: finishing that first", file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, note)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def exit_interrupted_before_training():
    """Ctrl-C before the first training step: nothing to save; exit code 130 at once.

    Not a normal shutdown: tearing down a daemon thread inside an XLA compile can abort
    the interpreter ("FATAL: exception not rethrown").
    """
    _exit_now(130, "interrupted before the first training step: nothing to save")
