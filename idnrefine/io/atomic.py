"""Atomic writes: write to a temporary name in the same folder, then rename.

An interrupted run leaves either the old file or the new one, never half a file, so a rerun can
trust that every file it finds is complete. The temporary file is ``.STEM.XXXXXXXX.tmpSUFFIX``
beside the target, and is removed when the write fails.

Files get the mode an ordinary ``open(path, "w")`` would give them (``0o666 & ~umask``), not the
``0600`` of :func:`tempfile.mkstemp`. An OS error of the write names the target file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

_UMASK_LOCK = threading.Lock()
#: temporary files being written now (by any thread): what :func:`remove_in_flight` deletes
_IN_FLIGHT: set[str] = set()
_IN_FLIGHT_LOCK = threading.Lock()


def remove_in_flight() -> None:
    """Delete the temporary files of writes still in progress, for a process about to ``os._exit``
    (a worker whose run died): their ``finally`` clauses will never run."""
    with _IN_FLIGHT_LOCK:
        names = list(_IN_FLIGHT)
    for name in names:
        with contextlib.suppress(OSError):
            os.unlink(name)


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows.

    Linux states it in ``/proc/self/status`` (kernel 4.7+): no race with threads creating files.
    Elsewhere the only way is to set and restore it; the lock keeps our own writers from seeing
    the momentary 0 (other threads' files could still be created with it in that instant).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0o022)
        os.umask(old)
    return old


def _names_target(exc: OSError, tmp: str | None) -> bool:
    """True when ``exc`` names no file or only our temporary one (then it is about the target)."""
    return exc.filename is None or (tmp is not None and str(exc.filename) == tmp)


def _about(path: Path, exc: OSError) -> OSError:
    """``exc`` re-made to name ``path`` (``OSError(errno, ...)`` picks the same subclass)."""
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    The temporary name keeps the suffix, so writers that choose a format by suffix still work.

    Raises:
        OSError: naming ``path`` (not the temporary name) when creating, writing or renaming fails.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # its own error names the folder it could not make
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    except OSError as exc:  # it names a random temporary name: name the file we were asked for
        raise _about(path, exc) from exc
    tmp_path = Path(tmp)
    with _IN_FLIGHT_LOCK:
        _IN_FLIGHT.add(tmp)
    try:
        try:
            mode = 0o666 & ~current_umask()
            if hasattr(os, "fchmod"):
                os.fchmod(fd, mode)
            else:  # pragma: no cover - Windows before 3.13
                os.chmod(tmp, mode)
        finally:
            os.close(fd)
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        if _names_target(exc, tmp):  # os.replace names the temporary file first
            raise _about(path, exc) from exc
        raise
    finally:
        with contextlib.suppress(OSError):  # never hide the write's own error behind the cleanup's
            tmp_path.unlink(missing_ok=True)
        with _IN_FLIGHT_LOCK:
            _IN_FLIGHT.discard(tmp)


def write_atomic(path: str | Path, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp_path)`` and rename the result onto ``path``."""
    with atomic_path(path) as tmp:
        writer(tmp)
    return Path(path)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    return write_atomic(path, lambda p: p.write_bytes(data))


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_atomic(path, lambda p: p.write_text(text))
