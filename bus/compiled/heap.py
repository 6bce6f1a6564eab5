"""Binary heaps in a 3-D int64 array, for the bus model (`bus.compiled.sched`): heap `row` is
``h[row, :cnt[row]]``, entries (key, seqno, slot), least (key, seqno) first. Compiled, no
allocation: push, pop the least, remove the entry at an index."""
from __future__ import annotations

from numba import njit

_JIT = dict(cache=True, nogil=True, _nrt=False)

@njit(**_JIT)
def _hpush(h, cnt, row, k1, k2, x):
    i = cnt[row]
    cnt[row] = i + 1
    while i > 0:
        p = (i - 1) >> 1
        if k1 < h[row, p, 0] or (k1 == h[row, p, 0] and k2 < h[row, p, 1]):
            h[row, i, 0] = h[row, p, 0]
            h[row, i, 1] = h[row, p, 1]
            h[row, i, 2] = h[row, p, 2]
            i = p
        else:
            break
    h[row, i, 0] = k1
    h[row, i, 1] = k2
    h[row, i, 2] = x


@njit(**_JIT)
def _hpop(h, cnt, row):
    """Remove the least entry; its slot."""
    top = h[row, 0, 2]
    n = cnt[row] - 1
    cnt[row] = n
    if n > 0:
        k1, k2, x = h[row, n, 0], h[row, n, 1], h[row, n, 2]
        i = 0
        while True:
            c = 2 * i + 1
            if c >= n:
                break
            if c + 1 < n and (h[row, c + 1, 0] < h[row, c, 0]
                              or (h[row, c + 1, 0] == h[row, c, 0] and h[row, c + 1, 1] < h[row, c, 1])):
                c += 1
            if h[row, c, 0] < k1 or (h[row, c, 0] == k1 and h[row, c, 1] < k2):
                h[row, i, 0] = h[row, c, 0]
                h[row, i, 1] = h[row, c, 1]
                h[row, i, 2] = h[row, c, 2]
                i = c
            else:
                break
        h[row, i, 0] = k1
        h[row, i, 1] = k2
        h[row, i, 2] = x
    return top


@njit(**_JIT)
def _hremove(h, cnt, row, i):
    """Remove entry i (not necessarily the least)."""
    n = cnt[row] - 1
    cnt[row] = n
    if i == n:
        return
    k1, k2, x = h[row, n, 0], h[row, n, 1], h[row, n, 2]
    j = i
    while j > 0:  # up
        p = (j - 1) >> 1
        if k1 < h[row, p, 0] or (k1 == h[row, p, 0] and k2 < h[row, p, 1]):
            h[row, j, 0] = h[row, p, 0]
            h[row, j, 1] = h[row, p, 1]
            h[row, j, 2] = h[row, p, 2]
            j = p
        else:
            break
    if j == i:  # down
        while True:
            c = 2 * j + 1
            if c >= n:
                break
            if c + 1 < n and (h[row, c + 1, 0] < h[row, c, 0]
                              or (h[row, c + 1, 0] == h[row, c, 0] and h[row, c + 1, 1] < h[row, c, 1])):
                c += 1
            if h[row, c, 0] < k1 or (h[row, c, 0] == k1 and h[row, c, 1] < k2):
                h[row, j, 0] = h[row, c, 0]
                h[row, j, 1] = h[row, c, 1]
                h[row, j, 2] = h[row, c, 2]
                j = c
            else:
                break
    h[row, j, 0] = k1
    h[row, j, 1] = k2
    h[row, j, 2] = x
