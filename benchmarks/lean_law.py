"""EXPERIMENTAL, benchmark only: the paper's law (25)-(27) for very large batches, commands only.

Moved out of :mod:`visform.control.ppc` (visform issue 20): nothing in the package calls it; ``benchmarks/run.py``
(``bench_law_kernel``) and ``tests/test_law.py`` do. It is built of the functions :func:`visform.control.ppc.ppc_k`
composes (:func:`~visform.control.ppc.clamped_k`, :func:`visform.funnel.eps_arg_k`,
:func:`~visform.control.ppc.command_from_eps_k`, :func:`~visform.control.ppc.funnel_at_k`), so it is the same law;
with one time for all it runs two compiled passes around numpy's vectorized logarithm of (22).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from visform import funnel
from visform.control.ppc import clamped_k, command_from_eps_k, funnel_at_k, in_image_k, ppc_k
from visform.geometry import Array
from visform.jit import kernel, prange

SHARED_FROM = 8  # followers per record from which ppc_commands takes the two-pass path around numpy's log


@kernel(parallel=True)
def _commands_shared(prm, kind, s, t, lam_hat, out):
    for i in prange(s.shape[0]):
        law = ppc_k(prm[kind[i]], s[i, 0], s[i, 1], t[0] if t.shape[0] == 1 else t[i], lam_hat[i])
        out[i, 0], out[i, 1], out[i, 2] = law.v, law.omega, law.rate


@kernel(parallel=True)
def _funnel_table(prm, t: float, F) -> None:
    for k in prange(prm.shape[0]):
        F[k, 0], F[k, 1], F[k, 2], F[k, 3], F[k, 4], F[k, 5], F[k, 6], F[k, 7] = funnel_at_k(prm[k], t)


@kernel(inline=True)
def lean_arg_k(prm, F, s0: float, s1: float) -> tuple[float, float]:
    """Pass 1 of the shared-time lean law for one follower: (22)'s log arguments at the clamped errors, with
    the funnel ``F`` of its record (:func:`funnel_at_k`); 1 where the measurement is not in the image (a finite
    placeholder: numpy's logarithm takes a slow path for NaN, 6x slower with half the balls lost, measured)."""
    c0 = clamped_k(s0 - prm["s_star"][0], F[2], F[4])[0]
    c1 = clamped_k(s1 - prm["s_star"][1], F[3], F[5])[0]
    if not in_image_k(prm, s0, s1):
        return 1.0, 1.0
    return funnel.eps_arg_k(c0, -F[2], F[4]), funnel.eps_arg_k(c1, -F[3], F[5])  # (22) up to its log and offset


@kernel(inline=True)
def lean_command_k(prm, F, s0: float, s1: float, lam_hat: float, log0: float, log1: float):
    """Pass 2: ``(v, omega, rate)`` from the logarithms of pass 1's arguments (numpy's, in between); the clamped
    errors again (cheaper than storing them); zero where the measurement is not in the image."""
    c0 = clamped_k(s0 - prm["s_star"][0], F[2], F[4])[0]
    c1 = clamped_k(s1 - prm["s_star"][1], F[3], F[5])[0]
    v, omega, rate, _, _, _ = command_from_eps_k(prm, s0, s1, lam_hat, c0, c1, log0 - F[6], log1 - F[7], F[2], F[3],
                                                 F[4], F[5])
    if not in_image_k(prm, s0, s1):
        return 0.0, 0.0, 0.0
    return v, omega, rate


# The lean passes run on flat views (s: 2n, A: 2n, out: 3n; 2-D indexing stops the vectorizer), in one of two
# loops around the same kernels: per follower, reading its record through kind, or per run of followers that
# share a record (kind constant over the run), where the record is read once and the compiler vectorizes the
# loop (lean_*_k are inlined, and a select replaces their branches).
@kernel
def _args_run(prm, F, s, A) -> None:
    for i in range(A.shape[0] // 2):
        A[2 * i], A[2 * i + 1] = lean_arg_k(prm, F, s[2 * i], s[2 * i + 1])


@kernel
def _commands_run(prm, F, s, lam_hat, A, out) -> None:
    for i in range(lam_hat.shape[0]):
        out[3 * i], out[3 * i + 1], out[3 * i + 2] = lean_command_k(prm, F, s[2 * i], s[2 * i + 1], lam_hat[i],
                                                                    A[2 * i], A[2 * i + 1])


@kernel(parallel=True)
def _args_each(prm, F, kind, s, A) -> None:
    """Pass 1 a follower at a time, its record through ``kind``."""
    for i in prange(kind.shape[0]):
        A[2 * i], A[2 * i + 1] = lean_arg_k(prm[kind[i]], F[kind[i]], s[2 * i], s[2 * i + 1])


@kernel(parallel=True)
def _commands_each(prm, F, kind, s, lam_hat, A, out) -> None:
    """Pass 2 a follower at a time."""
    for i in prange(kind.shape[0]):
        out[3 * i], out[3 * i + 1], out[3 * i + 2] = lean_command_k(prm[kind[i]], F[kind[i]], s[2 * i], s[2 * i + 1],
                                                                    lam_hat[i], A[2 * i], A[2 * i + 1])


@kernel(parallel=True)
def _lean_runs(second: bool, prm, F, kind, s, lam_hat, A, out, chunk: int) -> None:
    """Pass 1 or 2, a run of followers of one record at a time, ``chunk`` followers per parallel task."""
    n = kind.shape[0]
    for c in prange((n + chunk - 1) // chunk):
        a, stop = c * chunk, min(c * chunk + chunk, n)
        while a < stop:
            k = kind[a]
            b = a + 1
            while b < stop and kind[b] == k:
                b += 1
            if second:
                _commands_run(prm[k], F[k], s[2 * a:2 * b], lam_hat[a:b], A[2 * a:2 * b], out[3 * a:3 * b])
            else:
                _args_run(prm[k], F[k], s[2 * a:2 * b], A[2 * a:2 * b])
            a = b


@kernel
def runs_at_most(kind, limit: int) -> bool:
    """Whether ``kind`` is at most ``limit`` runs of equal entries (it stops counting past the limit)."""
    r = 1 if kind.shape[0] else 0
    for i in range(1, kind.shape[0]):
        r += kind[i] != kind[i - 1]
        if r > limit:
            return False
    return True


LEAN_CHUNK = 16_384  # followers per parallel task of the lean passes
RUNS_FROM = 32  # mean run length of kind from which the lean passes loop per run


def ppc_commands(params: np.ndarray, s: ArrayLike, t: ArrayLike, lam_hat: ArrayLike,
                 kind: ArrayLike | None = None) -> tuple[Array, Array, Array]:
    """``(v, omega, lam_hat')`` of :func:`ppc_k` for a flat batch of n followers, on all cores, no diagnostics.

    Large batches are mostly many copies of a few followers (a sweep runs one formation from many
    starts): ``params`` may then be K records and ``kind`` (n,) the index of each follower's, so a step
    reads its state and one index instead of a ~400-byte record. ``t`` is one time or one per follower.

    With one time for all and at least SHARED_FROM followers per record, the funnel of each record is computed
    once (:func:`funnel_at_k`) and the law runs in two compiled passes around numpy's vectorized logarithm of
    (22) (:func:`lean_arg_k`, then :func:`lean_command_k`: :func:`clamped_k`, :func:`visform.funnel.eps_arg_k`
    and :func:`command_from_eps_k`, the functions :func:`ppc_k` composes). numpy's logarithm may differ from the
    C library's in the last bit, so eps (22) may by an ulp of the logarithm: the commands agree within 1e-12
    relative, and near the set point of the centered transform, where eps is the difference of two nearly equal
    logarithms, within an absolute 1e-13 or so (an ulp of the log times the gains; ``tests/test_law.py``).

    Lay the batch out record by record (``kind`` sorted, or runs of at least RUNS_FROM followers on average):
    the passes then loop over each run with its record read once, a loop the compiler vectorizes (about 1.5x
    faster, measured in ``make bench``); any other order runs a follower at a time. Both give the same bits.
    """
    P = np.ascontiguousarray(np.asarray(params).view(np.ndarray).reshape(-1))
    s = np.asarray(s, float)
    if s.ndim != 2 or s.shape[1] != 2:
        raise ValueError(f"s: one measurement (p, q) per follower, shape (n, 2), got {s.shape}")
    s = np.ascontiguousarray(s)
    n = s.shape[0]
    if kind is not None and np.asarray(kind).dtype.kind not in "iu":
        raise ValueError(f"kind: integer indices, got {np.asarray(kind).dtype}")
    kind = np.arange(n) if kind is None else np.ascontiguousarray(kind, np.int64).reshape(-1)
    if kind.shape != (n,) or (n and (kind.min() < 0 or kind.max() >= P.shape[0])):
        raise ValueError(f"kind: one index in [0, {P.shape[0]}) per follower")
    out = np.empty((n, 3))
    tt = np.ascontiguousarray(np.asarray(t, float).reshape(-1))
    if tt.shape[0] not in (1, n):
        raise ValueError(f"t: one time, or one per follower ({n}), got {tt.shape[0]}")
    lam = np.ascontiguousarray(np.broadcast_to(np.asarray(lam_hat, float), (n,)))
    with np.errstate(all="ignore"):
        if tt.shape[0] != 1 or not np.isfinite(tt[0]) or SHARED_FROM * P.shape[0] > n:
            _commands_shared(P, kind, s, tt, lam, out)  # one pass: each record read once
            return out[:, 0], out[:, 1], out[:, 2]
        F = np.empty((P.shape[0], 8))
        _funnel_table(P, max(float(tt[0]), 0.0), F)
        A = np.empty(2 * n)  # pass 1's log arguments, then their logarithms
        s_flat, out_flat = s.reshape(-1), out.reshape(-1)
        if runs_at_most(kind, n // RUNS_FROM):
            _lean_runs(False, P, F, kind, s_flat, lam, A, out_flat, LEAN_CHUNK)
            np.log(A, out=A)
            _lean_runs(True, P, F, kind, s_flat, lam, A, out_flat, LEAN_CHUNK)
        else:
            _args_each(P, F, kind, s_flat, A)
            np.log(A, out=A)
            _commands_each(P, F, kind, s_flat, lam, A, out_flat)
    return out[:, 0], out[:, 1], out[:, 2]
