"""What every command-line entry point shares: logging, one-line errors, exit codes and `--debug`.

    def main(argv=None) -> int: ...                       # parse, work, return 0 (raise on failure)
    if __name__ == "__main__":
        sys.exit(entry.run(main, prog="python -m amc_jax.train"))

Exit codes: 0 success; 2 usage (argparse errors, a bad config key or value: `ConfigError`, `UsageError`); 1 an
expected runtime failure (missing or corrupt files, invalid data, a non-finite run, a full disk): one line on stderr,
`PROG: error: MESSAGE`; 75 (EX_TEMPFAIL, "try again") a training run stopped by SIGTERM / SIGINT after saving its
current step (`TrainingInterrupted`): the same command resumes it. Anything else is a bug and keeps its traceback.
`--debug` anywhere on the command line (or AMC_DEBUG=1) prints the traceback of expected failures too.

Logging: the `amc_jax` loggers print INFO (progress, "resumed from step N") to stderr; other libraries WARNING.
"""

from __future__ import annotations

import errno
import logging
import os
import sys
from collections.abc import Callable
from collections.abc import Sequence

__all__ = [
    "EXIT_INTERRUPTED",
    "EXIT_RUNTIME",
    "EXIT_USAGE",
    "exit_interrupted_now",
    "exit_on_startup_signals",
    "startup_over",
    "TrainingInterrupted",
    "UsageError",
    "describe",
    "is_expected",
    "run",
    "setup_logging",
]

EXIT_RUNTIME = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 75  # sysexits.h EX_TEMPFAIL: a temporary failure, rerunning the command is the remedy
DEBUG_FLAG = "--debug"
DEBUG_ENV = "AMC_DEBUG"


class UsageError(ValueError):
    """A command-line argument is wrong (exit 2)."""


class TrainingInterrupted(Exception):
    """A signal stopped training after the current step was saved; rerunning the same command resumes."""

    def __init__(self, signame: str, step: int, saved: bool, checkpoint_dir: str):
        self.signame, self.step, self.saved, self.checkpoint_dir = signame, step, saved, checkpoint_dir
        where = f"saved step {step} in {checkpoint_dir}" if saved else f"step {step} was already saved"
        if step == 0 and not saved:
            where = "no step had run; nothing to save"
        super().__init__(f"interrupted by {signame} at step {step}; {where}; rerun the same command to resume")


_startup: dict = {"over": False, "prog": None, "saved": "nothing was saved"}


def startup_over() -> None:
    """The training loop calls this when it installs its own signal handlers (`exit_on_startup_signals`)."""
    _startup["over"] = True


def exit_interrupted_now(signame: str, when: str) -> None:
    """Print `PROG: interrupted by SIG WHEN: nothing was saved; ...` and end the process at once with exit 75.

    For a signal that arrives while nothing of the run exists to save (start-up, or the loop before its first step:
    the first compile, the first batch). `os.write` / `os._exit`: no cleanup that could hang (e.g. on data workers
    the same group signal killed); files written before the loop are written atomically, so none is half-written."""
    prog = _startup["prog"] or os.path.basename(sys.argv[0] or "amc_jax")
    msg = f"{prog}: interrupted by {signame} {when}: {_startup['saved']}; rerun the same command\n"
    try:
        os.write(2, msg.encode())
    finally:
        os._exit(EXIT_INTERRUPTED)


STARTUP = "during start-up, before the training loop"


def exit_on_startup_signals(prog: str, when: str = STARTUP, saved: str = "nothing was saved") -> None:
    """Until the training loop installs its own handlers (which save and exit 75), SIGTERM / SIGINT end the process
    at once with exit 75 and one line saying that nothing was saved (`exit_interrupted_now`, `PROG: interrupted by
    SIG WHEN: ...`): before the loop nothing of the run's state exists to save, and imports, the data open, the model
    build, the teacher table or a restore may take minutes, longer than a scheduler's grace period. Call it first
    thing in an entry point (only in the main thread).

    An entry point without a training loop (eval, labels) never calls `startup_over`, so the handler stays in charge
    to the end: a signal at any point exits 75 with the one line (the label sidecar is written by rename; an eval
    report being written at that instant may be left partial, and the rerun rewrites it). `serve` calls
    `startup_over` when it starts serving (its own SIGTERM drain takes over; Ctrl-C is KeyboardInterrupt again).
    A pipeline of several loops (the quickstart) calls it again after each one, with `saved` saying what is kept."""
    import signal

    _startup["prog"] = prog
    _startup["saved"] = saved
    _startup["over"] = False  # a pipeline of loops (the quickstart) re-arms it between them

    def handle(signum, frame) -> None:
        del frame
        if _startup["over"]:  # the loop has run (its handler was installed): the default action, as before
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)
            return
        exit_interrupted_now(signal.Signals(signum).name, when)

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, handle)


def setup_logging(debug: bool = False) -> None:
    """INFO from amc_jax (DEBUG with --debug), WARNING from everything else, one format, on stderr.

    `force=True`: some import (absl, via orbax) may have configured the root logger already, which made a plain
    basicConfig a no-op and hid every info message of the trainer.
    """
    logging.basicConfig(
        level=logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )
    logging.getLogger("amc_jax").setLevel(logging.DEBUG if debug else logging.INFO)
    if not debug:
        for h in logging.getLogger().handlers:
            h.addFilter(_no_library_tracebacks)


def _no_library_tracebacks(record: logging.LogRecord) -> bool:
    """Keep a library's error record to its one-line message: orbax logs the traceback of a failed background save
    before re-raising it in the main thread, where the command reports it once (--debug keeps them). Some put the
    traceback in the message itself (orbax's signaling thread, when the disk filled up mid-save), so a library record
    keeps its first line only."""
    if record.name.startswith("amc_jax"):
        return True
    record.exc_info, record.exc_text, record.stack_info = None, None, None
    msg = record.getMessage()
    if "\n" in msg:
        record.msg, record.args = msg.split("\n", 1)[0] + " [...]", ()
    return True


def _chain(e: BaseException):
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


def _no_space(e: BaseException) -> BaseException | None:
    """The error in the chain that reports a full disk (an OSError, or tensorstore's ValueError quoting one)."""
    for x in _chain(e):
        if isinstance(x, OSError) and x.errno in (errno.ENOSPC, errno.EDQUOT):
            return x
        if "No space left on device" in str(x):
            return x
    return None


def _out_of_memory(e: BaseException) -> bool:
    return any(
        isinstance(x, MemoryError) or (type(x).__name__ == "XlaRuntimeError" and "RESOURCE_EXHAUSTED" in str(x))
        for x in _chain(e)
    )


def is_expected(e: BaseException) -> bool:
    """An error the user can act on from its message (bad input, missing file, full disk); False for a bug.

    ValueError, OSError and their subclasses (ConfigError, DatasetFormatError, SpecError, FileNotFoundError, ...),
    CheckpointError, FloatingPointError (a non-finite run) and out-of-memory are expected. A KeyError is expected
    only when it carries a sentence (the project raises those deliberately); a bare key is a bug.
    """
    if _no_space(e) is not None or _out_of_memory(e):
        return True
    if isinstance(e, KeyError):
        return bool(e.args) and isinstance(e.args[0], str) and " " in e.args[0]
    ckpt = sys.modules.get("amc_jax.training.checkpoints")  # never imported: not a CheckpointError (no jax import)
    if ckpt is not None and isinstance(e, ckpt.CheckpointError):
        return True
    return isinstance(e, ValueError | OSError | FloatingPointError)


def describe(e: BaseException) -> str:
    """One line for an expected error: its message (a KeyError's unquoted), the full-disk cause if any."""
    msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    msg = msg or type(e).__name__
    full = _no_space(e)
    if full is not None and "no space left on device" not in msg.lower():
        where = f" ({full.filename})" if getattr(full, "filename", None) else ""
        msg = f"{msg.splitlines()[0][:300]}: no space left on device{where}"
    elif _out_of_memory(e) and not isinstance(e, MemoryError):
        msg = f"out of memory: {msg.splitlines()[0]}"
    return " ".join(line.strip() for line in msg.splitlines() if line.strip())


def _debug_requested(argv: list[str]) -> tuple[list[str], bool]:
    debug = os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes", "on")
    if DEBUG_FLAG in argv:
        argv = [a for a in argv if a != DEBUG_FLAG]
        debug = True
    return argv, debug


def run(main: Callable[[list[str]], object], argv: Sequence[str] | None = None, *, prog: str | None = None) -> int:
    """Call `main(argv)` as a command: configure logging, map exceptions to exit codes (see the module docstring).

    Returns the exit code; `main` returning None or a non-int (some tools return their summary) counts as 0.
    """
    argv, debug = _debug_requested(list(sys.argv[1:] if argv is None else argv))
    prog = prog or os.path.basename(sys.argv[0] or "amc_jax")
    setup_logging(debug)
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse: 2 for usage, its message already printed; SystemExit("why"): exit 1
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(f"{prog}: error: {' '.join(str(e.code).split())}", file=sys.stderr)
        return EXIT_RUNTIME
    except TrainingInterrupted as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 128 + 2
    except Exception as e:  # noqa: BLE001 - sorted into expected (one line) and bugs (traceback) below
        from amc_jax.config import ConfigError

        if debug or not is_expected(e):
            raise
        code = EXIT_USAGE if isinstance(e, ConfigError | UsageError) else EXIT_RUNTIME
        print(f"{prog}: error: {describe(e)} (rerun with {DEBUG_FLAG} for the traceback)", file=sys.stderr)
        return code
    return rc if isinstance(rc, int) and not isinstance(rc, bool) else 0
