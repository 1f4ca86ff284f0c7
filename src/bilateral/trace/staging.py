"""Staged output files: a trace is written to ``NAME.partial`` and renamed into place at the end.

The rules, the same for `simulate` and `run`:

* The staging file is created exclusively (``O_EXCL``) and ``flock``-ed while it is written,
  so two runs in one directory never write one file: the second is refused (exit 4).
* A command that **succeeds** renames its staging file over the target (``os.replace``): an
  older trace of the same name is replaced only by a complete new one.
* A command that **fails after recording** (a fault, an interrupt, an I/O error) never
  replaces an existing file: its trace goes to the target name if that is free, else beside
  it under a unique ``STEM.YYYYmmddTHHMMSSZ.mcap``.  The caller prints where.
* A command that fails **before recording** removes its own, empty staging file; nothing else
  is touched.
* A crash leaves the staging file.  `bilateral inspect NAME.partial` reads it and
  ``--recover`` repairs it.  The next run keeps it, moved aside to a unique name, and says so.
"""

from __future__ import annotations

import errno
import fcntl
import io
import os
import stat
import time
from pathlib import Path

from ..errors import Busy

SUFFIX = ".partial"
# what the staging and kept-aside names (_unique's NAME.YYYYmmddTHHMMSSZ.999.partial) add to
# a file name at most: an output's own name must leave room for them
NAME_HEADROOM = len(".20261218T161259Z.999") + len(SUFFIX)


def staging_path(target: Path) -> Path:
    return target.with_name(target.name + SUFFIX)


def _exclusive(path, flags) -> int:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC | os.O_NOFOLLOW,
                 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # ours alone: O_EXCL has just made it
    return fd


def _unique(target: Path, tag: str) -> Path:
    stem, suffix = (target.stem, target.suffix) if target.suffix else (target.name, "")
    for i in range(1000):
        cand = target.with_name(f"{stem}.{tag}{'' if i == 0 else f'.{i}'}{suffix}")
        if not os.path.lexists(cand):
            return cand
    raise FileExistsError(errno.EEXIST, "no free name beside it", str(target))


def _link_no_clobber(src: Path, dst: Path) -> bool:
    """Give ``src`` the name ``dst`` only if ``dst`` does not exist (atomic: link, then
    unlink the old name).  False when ``dst`` exists."""
    try:
        os.link(src, dst)
    except FileExistsError:
        return False
    os.unlink(src)
    return True


class StagedOutput:
    """The staging file of one output; ``file`` is open for binary writing."""

    def __init__(self, target: Path):
        self.target = Path(target)
        self.path = staging_path(self.target)
        self.kept_aside: Path | None = None
        self.file: io.BufferedWriter | None = None
        self.final: Path | None = None

    def open(self) -> StagedOutput:
        for _ in range(3):
            try:
                # opened through open() so the file object's name is the path, for messages
                self.file = open(self.path, "wb", opener=_exclusive)  # noqa: SIM115 - ours to close
            except FileExistsError:
                self._existing()
                continue
            return self
        raise Busy(f"refused: {self.path} keeps reappearing; another run is writing "
                   f"{self.target}")

    def _existing(self) -> None:
        """A staging file is already there: a live run's (refuse) or a crashed one's (keep it,
        moved aside, and go on)."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except FileNotFoundError:
            return  # it just went: try again
        except OSError as e:
            raise Busy(f"refused: {self.path} is in the way ({e.strerror})") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise Busy(f"refused: another bilateral run is writing {self.target} "
                           f"(its staging file {self.path} is locked)") from None
            aside = _unique(self.path, time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
            os.rename(self.path, aside)
            self.kept_aside = aside
        finally:
            os.close(fd)

    def commit(self, success: bool) -> Path | None:
        """Close and put the file in place by the rules above; the path it ended at, or None
        when nothing had been recorded and the staging file was removed."""
        if self.file is not None and not self.file.closed:
            try:
                self.file.close()
            except OSError:
                pass  # a full disk at close: what reached the file is what there is
        if not self.path.exists():
            return None
        if success and self._replaceable():
            os.replace(self.path, self.target)
            self.final = self.target
        elif _link_no_clobber(self.path, self.target):
            self.final = self.target
        else:
            aside = _unique(self.target, time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
            if not _link_no_clobber(self.path, aside):
                self.final = self.path
                return self.path
            self.final = aside
        return self.final

    def _replaceable(self) -> bool:
        """The target is free or a regular file (checked again here: something else may have
        appeared there while the run ran; then the trace goes beside it instead)."""
        try:
            return stat.S_ISREG(os.lstat(self.target).st_mode)
        except FileNotFoundError:
            return True

    def discard(self) -> None:
        """Remove the staging file (nothing worth keeping was recorded)."""
        if self.file is not None and not self.file.closed:
            try:
                self.file.close()
            except OSError:
                pass
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
