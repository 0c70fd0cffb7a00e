"""Files and folders written whole: atomic files, whole run folders, strict JSON, the umask respected.

docs/files.md says what an existing output folder gets and why.
"""

from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

_umask_lock = threading.Lock()

#: the marker of a folder this package wrote (a run, a comparison): a folder with it may be replaced
MARKER = ".visform"


class OutputError(OSError):
    """An output path that cannot be written; the message names the path and the reason."""


def umask() -> int:
    """The process's umask (read without changing it for longer than a moment)."""
    with _umask_lock:
        mask = os.umask(0o22)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give a new file: 0o666 less the umask."""
    return 0o666 & ~umask()


def atomic_write(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename (:func:`atomic_file`).

    An interrupted run leaves either the old file, or none, never half of a new one. The file gets
    the mode a plain ``open`` would (0o666 less the umask), not mkstemp's 0o600.
    """
    with atomic_file(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


@contextlib.contextmanager
def atomic_file(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path`` for another writer (a program such as ffmpeg) to write ``path`` through:
    when the block ends cleanly the file is synced, given the mode a plain ``open`` would give and renamed to
    ``path``; an exception removes it. As with :func:`atomic_write`, an interrupted writer leaves the old file or
    none, never a part of a new one under the name (a kill leaves only the hidden ``.NAME.*SUFFIX``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fchmod(f.fileno(), file_mode())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, inf) replaced by None, recursively (dicts, lists, tuples)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if hasattr(obj, "item") and hasattr(obj, "dtype") and getattr(obj, "ndim", 1) == 0:  # numpy scalar
        return finite_or_none(obj.item())
    return obj


def json_dumps_strict(obj: Any, **kw: Any) -> str:
    """JSON text that every JSON reader accepts: NaN and inf become ``null`` (never bare ``NaN``)."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kw)


def check_output_dir(path: Path, what: str = "--out") -> Path:
    """Refuse, before any work, an output folder that cannot be made: a file, a path under a file, a folder
    that cannot be written. Returns the absolute path. Raises :class:`OutputError`."""
    path = Path(path).absolute()
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what}: {path} is not a folder")
    probe = path
    while not probe.exists():
        if probe.is_symlink():
            raise OutputError(f"{what}: {probe} is a broken link")
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{what}: {probe} is a file, so {path} cannot be a folder")
    parent = path.parent if path.exists() else probe
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: cannot write in {parent} (permission denied)")
    return path


def is_ours(path: Path) -> bool:
    """Whether ``path`` is a folder this package wrote (it has the marker), or empty."""
    path = Path(path)
    return path.is_dir() and ((path / MARKER).exists() or not any(path.iterdir()))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(dest: Path) -> None:
    """Remove the partial siblings ``.NAME.partial-PID-*`` of ``dest`` that a killed writer left."""
    dest = Path(dest)
    if not dest.parent.is_dir():
        return
    for p in dest.parent.glob(f".{dest.name}.partial-*"):
        try:
            pid = int(p.name.rsplit(".partial-", 1)[1].split("-")[0])
        except ValueError:
            continue
        if not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


@contextlib.contextmanager
def whole_dir(dest: Path, what: str = "--out") -> Iterator[Path]:
    """Write a folder whole: yield a hidden sibling ``.NAME.partial-PID-XXXX`` to write into; on a clean
    exit it replaces ``dest``. An exception (or a signal the caller turns into one) removes it; a kill
    leaves only the hidden sibling, which the next writer of ``dest`` removes.

    An existing ``dest`` is replaced only if this package wrote it (:data:`MARKER`) or it is empty; any
    other existing folder is refused (:class:`OutputError`): nothing of a user's is deleted.
    """
    dest = check_output_dir(dest, what)
    if dest.exists() and not is_ours(dest):
        raise OutputError(f"{what}: {dest} exists and is not a visform output folder; choose another "
                          "or remove it")
    dest.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(dest)
    prefix = f".{dest.name}.partial-{os.getpid()}-"
    try:
        tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=prefix))
        os.chmod(tmp, 0o777 & ~umask())
        yield tmp
        (tmp / MARKER).write_text("written whole by visform; see docs/files.md\n")
        _apply_umask(tmp)
        _swap_in(tmp, dest)
    except BaseException:
        # every partial folder of this process: also one a signal interrupted mkdtemp for, before it had a name
        for p in dest.parent.glob(glob.escape(prefix) + "*"):
            if not p.name.startswith(prefix + "old-"):  # _swap_in's aside folder may hold the previous run
                shutil.rmtree(p, ignore_errors=True)
        raise


def _apply_umask(root: Path) -> None:
    """Give every file and folder under ``root`` the mode a plain ``open``/``mkdir`` would (whoever wrote it)."""
    fmode, dmode = file_mode(), 0o777 & ~umask()
    for d, _dirs, names in os.walk(root):
        os.chmod(d, dmode)
        for n in names:
            os.chmod(os.path.join(d, n), fmode)


def _swap_in(tmp: Path, dest: Path) -> None:
    """Rename ``tmp`` to ``dest``; an old ``dest`` is first renamed aside, then removed. SIGTERM and SIGINT
    wait until both renames are done and the old folder is gone (a signal between the renames would leave
    neither folder in place; one delivered before the removal left the old run in a hidden folder: seen in
    tests/test_kill.py)."""
    import signal

    old = None
    blocked = {signal.SIGTERM, signal.SIGINT}
    masked = threading.current_thread() is threading.main_thread()
    if masked:
        signal.pthread_sigmask(signal.SIG_BLOCK, blocked)
    try:
        if dest.exists():
            old = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.partial-{os.getpid()}-old-"))
            os.rename(dest, old / "x")
        os.rename(tmp, dest)
        if old is not None:  # the swap is done: the old run is garbage (on an error above it is kept)
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if masked:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, blocked)
