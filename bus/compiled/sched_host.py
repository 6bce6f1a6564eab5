"""The Python side of the compiled bus model (`bus.compiled.sched`), called between steps: a larger
frame pool (`grow_pool`), the observation rows since the last drain (`obs_rows`), and the model's
arrays for checkpoints (`state`, `load_state`)."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from .sched import C_FREE_N, C_OBS_LOST, C_OBS_N, CF_POOL, MAX_DATA, N_POOL, OBS_NAMES, Sched, obs_clear

__all__ = ["grow_pool", "obs_rows", "state", "load_state"]

def grow_pool(S: Sched, capacity: int) -> Sched:
    """The model with a larger frame pool (between steps; nothing queued moves): a new `Sched`
    whose pool, data, free list and heaps hold `capacity` frames. Pool slots are never seen
    outside the model, so growing it changes no result."""
    P = S.pool.shape[0]
    P2 = int(capacity)
    if P2 <= P:
        return S
    pool = np.zeros((P2, N_POOL), np.int64)
    pool[:P] = S.pool
    data = np.zeros((P2, MAX_DATA), np.uint8)
    data[:P] = S.data
    nfree = int(S.ctr[C_FREE_N])
    free = np.zeros(P2, np.int32)
    free[:P2 - P] = np.arange(P2 - 1, P - 1, -1, dtype=np.int32)  # the new slots at the bottom of the stack
    free[P2 - P:P2 - P + nfree] = S.free[:nfree]
    width = max(P2, S.timers.shape[0], 1)
    heap = np.zeros((S.heap.shape[0], width, 3), np.int64)
    heap[:, :S.heap.shape[1]] = S.heap
    cfg = S.cfg.copy()
    cfg[CF_POOL] = P2
    ctr = S.ctr.copy()
    ctr[C_FREE_N] = nfree + P2 - P
    return S._replace(cfg=cfg, ctr=ctr, pool=pool, data=data, free=free, heap=heap)


def obs_rows(S: Sched, clear: bool = True) -> dict:
    """Copies of the observation columns since the last clear (OBS_NAMES) and `lost` (rows dropped)."""
    n = int(S.ctr[C_OBS_N])
    out: dict = {name: S.obs[:n, j].copy() for j, name in enumerate(OBS_NAMES)}
    out["lost"] = int(S.ctr[C_OBS_LOST])
    if clear:
        obs_clear(S)
    return out


def state(S: Sched) -> dict[str, np.ndarray]:
    """Every array of the model, copied (checkpoints, between steps; the heaps stay valid heaps)."""
    return {name: np.array(arr, copy=True) for name, arr in zip(S._fields, S)}


def load_state(S: Sched, d: Mapping[str, np.ndarray]) -> None:
    """Restore `state()` into a model made with the same numbers (configuration, tables and sizes)."""
    for name in ("cfg", "ft", "ids", "sync_wires"):
        if not np.array_equal(np.asarray(d[name]), getattr(S, name)):
            raise ValueError(f"bus model state of another configuration ({name})")
    for name, arr in zip(S._fields, S):
        src = np.asarray(d[name])
        if src.shape != arr.shape:
            raise ValueError(f"bus model state: {name} has shape {src.shape}, not {arr.shape}")
        arr[...] = src
