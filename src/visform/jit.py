"""One place decides how visform's kernels run: compiled by numba, or as plain Python.

Every equation that runs per frame (the laws, the filter, the loop's edges, the plant's arcs,
the measurement model, the metrics) is written once, as a scalar function of plain floats and
numpy records, in a form numba compiles and Python runs unchanged. :func:`kernel` compiles it
(numba's on-disk cache on: a second process does not recompile); with ``NUMBA_DISABLE_JIT=1`` the
same functions run as Python, slowly, for debugging.

No fast-math: the compiled and the plain-Python kernels then give the same bits (both call the C
library's ``exp``, ``log``, ``sin``, ``cos`` through :mod:`math`, and IEEE arithmetic elsewhere).
The tests check that identity on whole sweeps.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba
import numpy as np

# numba.config's settings are set at run time (numba has no type information for them): the ignores below
JIT = not numba.config.DISABLE_JIT  # pyright: ignore[reportPrivateImportUsage, reportAttributeAccessIssue]
_OPTIONS = dict(cache=True, error_model="numpy")


def cache_dir() -> Path:
    """Where the compiled kernels are cached: one folder per version of visform's sources.

    numba's own cache checks only the file of the function it compiles, not the kernels that function
    calls: after an edit of ``control/loop.py``, a cached ``sim/engine.run_k`` would keep running the old
    ``step_k``. Keying the folder on a hash of every source file of the package makes any edit start a
    fresh cache. ``NUMBA_CACHE_DIR``, when set, is used as it is.
    """
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "visform" / f"numba-{h.hexdigest()[:16]}"


if not os.environ.get("NUMBA_CACHE_DIR"):  # before any kernel is decorated (numba reads it then)
    numba.config.CACHE_DIR = str(cache_dir())  # pyright: ignore[reportPrivateImportUsage, reportAttributeAccessIssue]


def _stable_record_mangling() -> None:
    """Mangle a numpy record type into symbol names by its layout, not by numba's per-process type code.

    numba names a compiled specialization after its argument types; for a record it uses ``Record._code``, a
    counter of the process that compiled it. The state records differ by latency (``state_dtype(L)``: the
    ``hist`` fields hold L + 1 commands), so a kernel specialized for latency 0 in one process and for latency 2
    in another could get the same symbol name; a third process that loads both from the on-disk cache then ran
    one with the other's field offsets: other numbers than a fresh process gives, and writes past the record
    (glibc: "corrupted size vs. prev_size"). Measured: run 251 of sweeps/certificate_soundness.toml gave a
    funnel ratio of 0.398 alone and 4.47 after run 250 (latency 0), with the sampled law as with the certified
    one. The record's name lists every field, type, offset and its size: its hash names the same layout the same
    in every process and different layouts differently (tests/test_soundness.py).
    """
    from numba.core.types import npytypes

    def mangling_args(self):
        return type(self).__name__, ("r" + hashlib.sha256(self.name.encode()).hexdigest()[:20],)

    npytypes.Record.mangling_args = property(mangling_args)  # pyright: ignore[reportAttributeAccessIssue]


_stable_record_mangling()


def cache_lock() -> Any:
    """A lock across the processes of this machine on numba's cache folder (``filelock``, the ray extra): hold it
    while compiling kernels that other processes may be compiling too (numba's cache is not safe for concurrent
    writes of different specializations of one function: see :func:`visform.sweep.backends.warm_up`)."""
    from filelock import FileLock

    folder = Path(numba.config.CACHE_DIR)  # pyright: ignore[reportPrivateImportUsage, reportAttributeAccessIssue]
    folder.mkdir(parents=True, exist_ok=True)
    return FileLock(folder / "visform-compile.lock")


def kernel(fn: Callable | None = None, *, parallel: bool = False, allocates: bool = False,
           inline: bool = False) -> Any:
    """``numba.njit`` with visform's options (cache, numpy error model, no fast-math).

    Kernels run without numba's reference counting unless they ``allocate`` arrays: with it, every
    array (or view of a record's field) handed from one kernel to another costs two atomic
    operations, which in the per-frame loops was about half of the run time (measured). An ``inline``
    kernel is always inlined into its callers (LLVM's ``alwaysinline``): a loop that calls it can then be
    vectorized whatever LLVM's inliner would have decided (a call in a loop stops the vectorizer).
    """

    def wrap(f: Callable) -> Any:
        # _nrt: numba's own switch of reference counting, not in its typed signature
        return numba.njit(parallel=parallel, _nrt=allocates, forceinline=inline, **_OPTIONS)(f)  # pyright: ignore[reportCallIssue]

    return wrap if fn is None else wrap(fn)


def entry_point(fn: Any, *args: Any) -> Callable:
    """The compiled code of kernel ``fn`` for the types of ``args``, callable without numba's dispatch (``fn``
    itself with ``NUMBA_DISABLE_JIT=1``); compiled now if it was not.

    numba's dispatcher types every argument on every call; for a structured array it looks the dtype up in a
    dictionary, and a dtype equal to, but not the same object as, the one it saw first costs a full comparison
    of the ~40 fields: ``Follower.update`` took 4.4 us for every controller after the first in a process, 1.2 us
    through the entry point (measured). The entry point skips that: only for arguments of exactly these types
    (the caller keeps that promise; :class:`visform.Follower` re-resolves when its state array is replaced).
    """
    if not JIT:
        return fn
    sig = tuple(numba.typeof(a) for a in args)
    fn.compile(sig)  # from the on-disk cache when it is there
    return fn.overloads[sig].entry_point


def batch(fn: Callable, nout: int = 1) -> Callable:
    """The batch-first form of a scalar kernel: its arguments broadcast, one call per element.

    For analysis on output samples (figures, results, tests); the hot loops call the scalar
    kernels from compiled loops of their own.
    """
    vec = np.vectorize(fn, otypes=[float] * nout)

    def batched(*args: Any) -> Any:
        with np.errstate(all="ignore"):
            return vec(*args)

    batched.__doc__ = f"Batch-first form of :func:`{fn.__name__}` (arguments broadcast).\n\n{fn.__doc__ or ''}"
    batched.__name__ = fn.__name__
    return batched


prange = numba.prange
