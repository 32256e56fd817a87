r"""Compiled enumeration of the range-consistent labellings (:mod:`.ranges`).

:func:`best_per_label` is :func:`.ranges.best_per_label_numpy` written as loops that numba
compiles (:data:`COMPILED`): the same labellings grown detection by detection in the same
order, scored incrementally, the same budget check after each detection. The NumPy version
builds a new (L, e) array per label and detection; in the loop (8 robots, PGO) it took ~3 ms
an env step, ~10 % of the tracker's time. The scores agree to rounding (the pair terms are
summed left to right here, pairwise there), tested against the NumPy version in
``tests/test_matching_ranges.py``; without numba the NumPy version runs.

Shapes: ``padded`` (D, R + 1, D, R + 1) pair scores with a zero clutter label ``R``;
``allowed`` (D, R) labels a positive pair supports; ``best`` (D, R + 1) written in place.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..pgo.np_gram import COMPILED, jit

__all__ = ["best_per_label", "COMPILED"]


def _free(labs: np.ndarray, row: int, e: int, k: int) -> bool:
    """Whether labelling ``row`` leaves robot ``k`` unused in its first ``e`` detections."""
    for q in range(e):
        if labs[row, q] == k:
            return False
    return True


def _grow_count(labs: np.ndarray, n_l: int, allowed: np.ndarray, e: int) -> int:
    """How many labellings the ``n_l`` ones become when detection ``e`` is labelled."""
    cnt = n_l
    for k in range(allowed.shape[1]):
        if allowed[e, k]:
            for row in range(n_l):
                if _free(labs, row, e, k):
                    cnt += 1
    return cnt


def _enumerate(padded: np.ndarray, allowed: np.ndarray, budget: int,
               best: np.ndarray) -> bool:  # pragma: no cover - compiled (tested via py_func)
    d, r = padded.shape[0], padded.shape[1] - 1
    labs = np.zeros((1, max(d, 1)), dtype=np.int64)
    score = np.zeros(1)
    n_l = 1
    for e in range(d):
        cnt = _grow_count(labs, n_l, allowed, e)
        if cnt > budget:
            return False
        new_l = np.empty((cnt, max(d, 1)), dtype=np.int64)
        new_s = np.empty(cnt)
        for row in range(n_l):  # detection e as clutter first, as the NumPy version
            new_l[row, :e] = labs[row, :e]
            new_l[row, e] = r
            new_s[row] = score[row]
        pos = n_l
        for k in range(r):
            if not allowed[e, k]:
                continue
            for row in range(n_l):
                if not _free(labs, row, e, k):
                    continue
                add = 0.0
                for q in range(e):
                    add += padded[q, labs[row, q], e, k]
                new_l[pos, :e] = labs[row, :e]
                new_l[pos, e] = k
                new_s[pos] = score[row] + add
                pos += 1
        labs, score, n_l = new_l, new_s, cnt
    best[:] = -np.inf
    for row in range(n_l):
        for e in range(d):
            if score[row] > best[e, labs[row, e]]:
                best[e, labs[row, e]] = score[row]
    return True


_free = jit(_free)  # first: the kernels below call it by this global name
_grow_count = jit(_grow_count)
_KERNEL: Any = jit(_enumerate)


def best_per_label(padded: np.ndarray, allowed: np.ndarray, budget: int) -> np.ndarray | None:
    """(D, R + 1) best total score per detection and label, or None when more than
    ``budget`` labellings would be scored (see the module docstring)."""
    best = np.empty(padded.shape[:2])
    ok = _KERNEL(np.ascontiguousarray(padded, dtype=np.float64),
                 np.ascontiguousarray(allowed, dtype=np.bool_), int(budget), best)
    return best if ok else None
