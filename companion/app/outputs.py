"""Where results go: every output path is checked before anything flies, so that a flight is
never followed by a traceback about a file it cannot write.

``-`` names standard output wherever a JSON file is accepted.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
from pathlib import Path

from companion.errors import ConfigError

STDOUT = "-"
LOCK_FILE = ".aerograsp.lock"


def _blocking_file(path: Path) -> Path | None:
    """The first existing non-directory on the way to ``path`` (``path`` itself excluded)."""
    for parent in reversed(path.absolute().parents):
        if parent.exists() and not parent.is_dir():
            return parent
    return None


def prepare_output_dir(flag: str, path: str | Path) -> Path:
    """Create the directory ``path`` (and its parents) and prove it writable, or one ConfigError."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag} = {str(p)!r}: exists and is not a directory")
    blocker = _blocking_file(p)
    if blocker is not None:
        raise ConfigError(f"{flag} = {str(p)!r}: {blocker} is a file, not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".aerograsp-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag} = {str(p)!r}: cannot write there ({exc.strerror or exc})") from None
    return p


def check_output_file(flag: str, path: str | Path | None) -> None:
    """Prove that ``path`` can be written (``-`` and None always can), leaving no trace."""
    if path is None or str(path) == STDOUT:
        return
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag} = {str(p)!r}: is a directory, not a file")
    blocker = _blocking_file(p)
    if blocker is not None:
        raise ConfigError(f"{flag} = {str(p)!r}: {blocker} is a file, not a directory")
    if not p.parent.is_dir():
        raise ConfigError(f"{flag} = {str(p)!r}: directory {p.parent} does not exist")
    existed = p.exists()
    try:
        if existed:
            with open(p, "ab"):
                pass
        else:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            p.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag} = {str(p)!r}: cannot write there ({exc.strerror or exc})") from None


def write_json(path: str | Path, text: str, stdout=None) -> None:
    """Write JSON ``text`` to ``path``, or to ``stdout`` (default: standard output) for ``-``."""
    if str(path) == STDOUT:
        stream = stdout or sys.stdout
        stream.write(text.rstrip("\n") + "\n")
        stream.flush()
        return
    try:
        Path(path).write_text(text.rstrip("\n") + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--json = {str(path)!r}: cannot write there ({exc.strerror or exc})") from None


def shipped_dir(folder: str) -> Path:
    """A folder of files shipped beside the package (``systemd``, ``foxglove``): a source
    checkout's own, else the copies a wheel installs under <prefix>/share/aerograsp/."""
    checkout = Path(__file__).resolve().parents[2] / folder
    return checkout if checkout.is_dir() else Path(sys.prefix) / "share" / "aerograsp" / folder


def directory_named(flag: str | None, directory: Path) -> str:
    """How a message names ``directory``: by the option that gave it, or as the default it is (``flag`` None)."""
    return f"{flag} = {str(directory)!r}" if flag else f"the directory {str(directory)!r}"


@contextlib.contextmanager
def directory_lock(flag: str | None, directory: Path):
    """Hold ``directory`` (named by ``flag``; None: a default one) for this process while a sweep
    or a search works in it: a second one there is refused (the lock goes with the process,
    however it ends)."""
    where = directory_named(flag, directory)
    try:
        lock = open(Path(directory) / LOCK_FILE, "a")
    except OSError as exc:
        raise ConfigError(f"{where}: cannot open its lock file {LOCK_FILE} ({exc.strerror or exc})") from None
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"{where}: another aerograsp sweep or tune is working there now") from None
        yield
