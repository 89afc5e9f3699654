"""What every command that writes results shares: safe names, atomic JSON files, content
digests, output directories and the one-writer lock.

- :func:`check_name` is applied to every string from a config or the command line that becomes
  part of a path (spec names above all), so nothing escapes ``--out``.
- :func:`write_json` replaces a file atomically (write ``.tmp``, fsync, rename): a reader, or a
  run that is killed, sees the old file or the new one, never half of one.
- :func:`digest` hashes a JSON-able value canonically; run directories record the digests of the
  inputs each phase read (:mod:`marlrefine.pipeline`).
- :class:`DirectoryLock` holds ``DIR/.lock`` with ``flock``: a second writer fails at once with a
  line that names the holder; the kernel drops the lock when its holder dies, so a lock left by
  ``kill -9`` never blocks the next run.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from marlrefine.errors import RunDirError

NAME_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_-]{0,63}")


def check_name(value: Any, what: str) -> str:
    """``value`` if it is a safe file-name component, else a one-line error naming ``what``."""
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value):
        raise RunDirError(f"{what} {value!r} is not a valid name: use 1-64 letters, digits, '_' or '-', "
                          f"starting with a letter or '_' (it becomes part of file names)")
    return value


def digest(value: Any) -> str:
    """A short, canonical SHA-256 of a JSON-able value (sorted keys, tuples as lists)."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def write_atomic(path: str | os.PathLike[str], write: Callable[[Path], Any]) -> Path:
    """Replace ``path`` atomically: ``write(tmp)`` fills ``PATH.tmp``, which is then renamed over
    ``path`` (a reader, or a run that is killed, sees the old file or the new one)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed write (a full disk) leaves no partial file behind
        raise
    os.replace(tmp, path)
    return path


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Replace ``path`` by ``text`` atomically, fsync'd before the rename."""
    def write(tmp: Path) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    return write_atomic(path, write)


def write_json(path: str | os.PathLike[str], data: Any, sort_keys: bool = False) -> Path:
    """Write ``data`` as indented JSON, atomically; non-finite floats are refused (not valid JSON)."""
    return write_text(path, json.dumps(data, indent=2, allow_nan=False, sort_keys=sort_keys) + "\n")


def read_json(path: str | os.PathLike[str], fix: str) -> Any:
    """``path``'s JSON, or a one-line RunDirError saying it is damaged and ``fix``."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunDirError(f"'{path}' is damaged (not JSON: {e}); {fix}") from None


def prepare_dir(path: str | os.PathLike[str], flag: str = "--out") -> Path:
    """Create ``path`` (and parents) for writing, or say in one line why it cannot be used."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunDirError(f"{flag} '{path}' is a file, not a directory; pass a directory path")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"cannot create {flag} '{path}': {e.strerror}; pass a writable directory") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise RunDirError(f"{flag} '{path}' is not writable; pass a writable directory")
    return path


def prepare_parent(path: str | os.PathLike[str], flag: str) -> Path:
    """Make sure the file ``path`` can be written: its folder is created, a folder at it refused."""
    path = Path(path)
    if path.is_dir():
        raise RunDirError(f"{flag} '{path}' is a directory; pass a file path")
    prepare_dir(path.parent if str(path.parent) else Path("."), f"the folder of {flag}")
    return path


class DirectoryLock:
    """Exclusive ``flock`` on ``DIR/.lock`` for as long as the ``with`` block runs.

    The file keeps the holder's pid and command line (for the error of the next writer); it is
    left in place on exit, but the lock itself dies with the process.
    """

    def __init__(self, directory: str | os.PathLike[str], what: str = "run directory"):
        self.directory, self.what = Path(directory), what
        self._fh: TextIO | None = None

    def __enter__(self) -> DirectoryLock:
        import fcntl

        prepare_dir(self.directory)
        path = self.directory / ".lock"
        fh = open(path, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise RunDirError(f"{self.what} '{self.directory}' is in use by {holder}; wait for it to finish, "
                              f"or use another --out") from None
        fh.seek(0)
        fh.truncate()
        command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "python"
        fh.write(f"pid {os.getpid()} ({command[:200]})\n")
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fh is not None:
            self._fh.close()  # closing the descriptor releases the flock
            self._fh = None
