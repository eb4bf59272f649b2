"""One process per work directory: `WORKDIR/.amc_lock`, held with `fcntl.flock` for the life of a run.

Two runs on one workdir delete each other's steps and overwrite `config.json`; the second is refused at once with
`WorkdirLockedError` naming the holder (pid, host, start time, read from the lock file). The kernel drops a flock
when its process dies, however it dies, so a lock is never stale in the flock sense; a lock file that still names a
holder (it is emptied on a clean release) was left by a process that died, and is taken over with a warning naming
it. On a file system without working flock (some network mounts) the lock is skipped with a warning.

Multi-process runs: only process 0 locks (the others share its workdir by design).
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import json
import logging
import os
import socket
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LOCK_FILE", "WorkdirLockedError", "workdir_lock"]

log = logging.getLogger(__name__)

LOCK_FILE = ".amc_lock"


class WorkdirLockedError(OSError):
    """Another live process holds the work directory."""


def _holder(text: str) -> dict | None:
    try:
        d = json.loads(text)
    except ValueError:
        return None
    return d if isinstance(d, dict) else None


def _describe(h: dict | None) -> str:
    if not h:
        return "another process (the lock file names none)"
    return f"pid {h.get('pid')} on host {h.get('host')} (started {h.get('started')})"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def workdir_lock(workdir: str | os.PathLike, *, enabled: bool = True) -> Iterator[Path | None]:
    """Hold `workdir/.amc_lock` for the block (creating `workdir`); raise WorkdirLockedError if a live process
    holds it."""
    if not enabled:
        yield None
        return
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                holder = _holder(os.pread(fd, 4096, 0).decode(errors="replace"))
                raise WorkdirLockedError(
                    f"{workdir} is in use by {_describe(holder)}: one run per --workdir (wait for it to end, stop it, "
                    "or choose another --workdir)"
                ) from None
            log.warning("cannot lock %s (%s): running without a workdir lock", path, e)
            os.close(fd)
            fd = -1
            yield None
            return
        old = _holder(os.pread(fd, 4096, 0).decode(errors="replace"))
        if old:
            pid = old.get("pid")
            same_host = old.get("host") == socket.gethostname()
            state = "is not running" if same_host and isinstance(pid, int) and not _alive(pid) else "holds no lock"
            log.warning("taking over the stale workdir lock of %s: it %s (it died without releasing it)",
                        _describe(old), state)  # fmt: skip
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        os.fsync(fd)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)  # released cleanly: the next run sees no holder
    finally:
        if fd >= 0:
            os.close(fd)  # closing drops the flock
