"""Parallel nodes (opt-in): a second thread runs controller steps while the step goes on.

The three controller kernels are half of a lockstep step, and they are independent between the
points where the bus model needs what they produce. A node's kernel runs when its sensor frame
is delivered; what it sends then (its command, on some steps its heartbeat) must be queued at
that bus time, before the bus model picks the next frame. The bus model needs only a frame's
ID and length for that: frame times are worst-case stuffed, so they do not depend on the data.
So the step hands node r's answer (`node.node_answer`) to a worker thread and queues the frames
the answer will send, with their IDs and lengths and no data yet; the data are filled in when
the worker is done ("the join"):

  * the step joins before anything reads what the worker writes: node r takes another frame or
    a timer, a frame of r is delivered to a node, the first node's catalog counts an unknown
    ID (the worker reads those counts for the heartbeat), the end of the step's bus time;
  * a frame of r delivered before the join goes to the log with its data filled in at the join;
  * while a frame without data is out, the plant side's frames wait in delivery order (the
    bridge takes them at the join), so the bridge sees every frame in the order it would;
  * a node answers on the step's thread when its answer sends weights (their frame count
    depends on W), when it has no measurement (0 V, nothing to gain), when the worker is busy
    with another node, and for nodes whose command or heartbeat might not encode (a voltage
    limit or a step count beyond the DBC's ranges: `frame_lengths`).

Each thread has its own scratch (the node's decode and frame buffers, the re-entry search's
reference, the HMAC context), so the results are bit-identical to the serial step: the same
operations on the same data, in the same order for everything that is shared.

Only fault-free runs without Network FMUs run nodes in parallel (the manipulator and the
Network FMUs read every frame's data at delivery); the others run serial. The worker spins
between tasks: it holds the second core for the whole chunk, so the mode is opt-in
(`Cosimulation(..., parallel_nodes=True)`, `wmr-cosim run --parallel-nodes`).
"""
from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from wmr_cosim.bus.compiled.codec import encode_command, encode_heartbeat
from wmr_cosim.bus.compiled.frames import make_frames
from wmr_cosim.bus.compiled.secoc import PDU_COMMAND, PDU_HEARTBEAT, frame_sign

from .node import node_answer
from .nodestate import I_AUTH, I_CMD_ID, I_HB_ID, I_INDEX, I_MAC_BYTES

__all__ = ["ParNodes", "make_par", "par_view", "frame_lengths", "worker_loop", "worker_answer", "NodeWorker",
           "atomic_load", "atomic_store", "atomic_claim", "cpu_relax", "C_POSTED", "C_R", "C_K", "C_QUIT", "C_DONE",
           "C_TAKEN", "P_ON", "P_BUSY", "P_NFR", "P_ERR",
           "FR_FID", "FR_FLAGS", "FR_DLEN", "FR_POOL", "FR_LOG", "FR_BQ"]

_JIT = dict(cache=True, nogil=True, _nrt=False)
# ParNodes.ctl: the two threads' words, a cache line each: the step's thread writes the first
# (the posted task count, the task, quit), the worker the second (tasks done), both the third
# (tasks claimed: the worker takes a task by counting it claimed, or the step's thread takes it
# back at the join, when the worker has not started it: a worker the OS has preempted)
C_POSTED, C_R, C_K, C_QUIT = 0, 1, 2, 3
C_DONE = 8
C_TAKEN = 16
# ParNodes.iv (the step's thread only)
P_ON, P_BUSY, P_NFR, P_ERR = range(4)
# ParNodes.fr: the frames the worker's answer will send, queued without data
FR_FID, FR_FLAGS, FR_DLEN, FR_POOL, FR_LOG, FR_BQ = range(6)


# ------------------------------------------------------------------------------------- atomics

def _ptr(context, builder, sig, args):
    aryty = sig.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    return cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])


@intrinsic
def atomic_load(typingctx, arr, idx):
    """arr[idx] (int64), an acquire load: what the other thread wrote before its release is seen."""
    def cg(context, builder, sig, args):
        return builder.load_atomic(_ptr(context, builder, sig, args), "acquire", 8)
    return types.int64(arr, idx), cg


@intrinsic
def atomic_store(typingctx, arr, idx, val):
    """arr[idx] = val (int64), a release store: everything written before it is seen with it."""
    def cg(context, builder, sig, args):
        builder.store_atomic(args[2], _ptr(context, builder, sig, args), "release", 8)
        return context.get_dummy_value()
    return types.void(arr, idx, val), cg


@intrinsic
def atomic_claim(typingctx, arr, idx, old, new):
    """arr[idx]: old -> new if it holds old (compare-and-swap); True if this thread swapped."""
    def cg(context, builder, sig, args):
        res = builder.cmpxchg(_ptr(context, builder, sig, args), args[2], args[3], "acq_rel", "acquire")
        return builder.extract_value(res, 1)
    return types.boolean(arr, idx, old, new), cg


@intrinsic
def cpu_relax(typingctx):
    """The x86 PAUSE hint in a spin loop (nothing elsewhere)."""
    def cg(context, builder, sig, args):
        import platform

        if platform.machine() in ("x86_64", "AMD64", "i686"):
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), []),
                                                "llvm.x86.sse2.pause")
            builder.call(fn, [])
        return context.get_dummy_value()
    return types.void(), cg


@intrinsic
def sched_yield(typingctx):
    """libc's sched_yield(): a worker that has spun long without a task lets others run."""
    def cg(context, builder, sig, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(32), []), "sched_yield")
        builder.call(fn, [])
        return context.get_dummy_value()
    return types.void(), cg


# ------------------------------------------------------------------------------------- state

class ParNodes(NamedTuple):
    ctl: np.ndarray  # int64[24]: C_* (posted task count, its node and step, quit; done count; claimed count)
    iv: np.ndarray  # int64[8]: P_* (on, the node whose answer is out or -1, its frames, error)
    fr: np.ndarray  # int64[4, 6]: FR_* of each frame the answer out will send
    lens: np.ndarray  # int64[R, 2]: node r's command and heartbeat frame lengths (0: answers serial)
    Nd: tuple  # the worker's Nodes: the shared arrays, its own scratch
    Ct: tuple  # the worker's Ctls: the shared arrays, its own ref2
    KC: tuple  # the worker's copy of the command-key HMAC context
    OUT: tuple  # Frames: what the worker's answer sent
    BQ: tuple  # Frames: the plant side's frames held while a frame without data is out


# The worker's own copies: scratch (the decode and frame buffers, the re-entry search's reference)
# and the per-robot rows that are smaller than a cache line or two, so that two threads writing
# their robots' rows never write the same line ("false sharing": measured, it cost the step's
# thread about as much as the worker saved it). The rows of the robot whose answer is out are
# copied in when it is posted and back at the join (`chunk._par_rows`).
SCRATCH = {"Nd": ("sb", "si", "sf"), "Ct": ("ref2",)}
PRIVATE_ROWS = {"Nd": ("fv",), "Ct": ("beta", "xi_prev", "varrho", "tel", "gbuf", "ref")}


def _own(a: np.ndarray) -> np.ndarray:
    """A zeroed array like a, starting on a cache line of its own and ending before the next one."""
    raw = np.zeros(a.nbytes + 128, np.uint8)
    o = (-raw.ctypes.data) % 64
    return raw[o:o + a.nbytes].view(a.dtype).reshape(a.shape)


def make_par(R: int, Nd, Ct, per_step: int) -> dict:
    """The arrays a ParNodes keeps across chunks (par_view puts them over the current node arrays).
    The held plant-side frames are at most one step's deliveries (`per_step`): every step joins at
    its end, and every join hands them to the bridge."""
    P = {"ctl": _own(np.zeros(24, np.int64)), "iv": np.zeros(8, np.int64), "fr": np.full((4, 6), -1, np.int64),
         "lens": np.zeros((max(1, R), 2), np.int64), "OUT": make_frames(8),
         "BQ": make_frames(max(64, int(per_step)))}
    for part, X in (("Nd", Nd), ("Ct", Ct)):
        for f in SCRATCH[part] + PRIVATE_ROWS[part]:
            P[f] = _own(getattr(X, f))
    return P


def par_view(P: dict, Nd, Ct, KC) -> ParNodes:
    """The chunk's ParNodes: the node arrays of this chunk (they may have been grown) with the
    worker's own scratch and rows, and a copy of the HMAC context (its state is scratch)."""
    if "KC" not in P or len(P["KC"]) != len(KC):
        P["KC"] = type(KC)(*(np.array(a, copy=True) for a in KC))
    P["iv"][P_BUSY] = -1
    own = {part: {f: P[f] for f in SCRATCH[part] + PRIVATE_ROWS[part]} for part in ("Nd", "Ct")}
    return ParNodes(P["ctl"], P["iv"], P["fr"], P["lens"], Nd._replace(**own["Nd"]), Ct._replace(**own["Ct"]),
                    P["KC"], P["OUT"], P["BQ"])


@njit(**_JIT)
def frame_lengths(L, KC, iv, u_limit, k_last, lens, buf):
    """lens[r] = (command, heartbeat) frame lengths of node r if every answer of the run encodes
    (every voltage in [-u_limit, u_limit], every step in [0, k_last], the heartbeat's states and
    saturated reject count: the DBC's ranges are intervals, so their ends decide), else (0, 0)."""
    for r in range(lens.shape[0]):
        rob = iv[r, I_INDEX]
        lim = u_limit[r]
        nc = -1
        nh = -1
        ok = True
        for k in (np.int64(0), k_last):
            for uR in (-lim, lim):
                for uL in (-lim, lim):
                    n = encode_command(L, rob, k, uR, uL, buf)
                    if n > 0 and iv[r, I_AUTH]:
                        n = frame_sign(KC, iv[r, I_CMD_ID], buf, PDU_COMMAND, n, iv[r, I_MAC_BYTES], buf[64:])
                    ok = ok and n > 0 and (nc < 0 or n == nc)
                    nc = n
            for state in (2, 3):
                for rej in (0, 65535):
                    n = encode_heartbeat(L, rob, k, state, rej, buf)
                    if n > 0 and iv[r, I_AUTH]:
                        n = frame_sign(KC, iv[r, I_HB_ID], buf, PDU_HEARTBEAT, n, iv[r, I_MAC_BYTES], buf[64:])
                    ok = ok and n > 0 and (nh < 0 or n == nh)
                    nh = n
        lens[r, 0] = nc if ok else 0
        lens[r, 1] = nh if ok else 0


# ------------------------------------------------------------------------------------- the worker

@njit(**_JIT)
def worker_answer(P, WS, KW, L):
    """The posted answer (node ctl[C_R], step ctl[C_K]) on the worker's arrays: the worker's one
    task, and what the step's thread runs when it takes a task back."""
    node_answer(P.Nd, P.Ct, WS, KW, P.KC, P.OUT, L, P.ctl[C_R], P.ctl[C_K], False)


@njit(**_JIT)
def worker_loop(P, WS, KW, L):
    """The worker thread's chunk: answer every posted (node, step) until told to quit."""
    ctl = P.ctl
    done = atomic_load(ctl, C_DONE)
    idle = 0
    while True:
        posted = atomic_load(ctl, C_POSTED)
        if posted > done:
            if atomic_claim(ctl, C_TAKEN, posted - 1, posted):  # (else the step's thread took it back)
                worker_answer(P, WS, KW, L)
                atomic_store(ctl, C_DONE, posted)
            done = posted
            idle = 0
        elif atomic_load(ctl, C_QUIT):
            return
        else:
            cpu_relax()
            idle += 1
            if idle > 100000:  # no task for a long while (about a millisecond): be polite
                sched_yield()


class NodeWorker:
    """The worker thread of one chunk (`with NodeWorker(X): run_chunk(*X, ...)`); nothing when the
    chunk's ParNodes is off."""

    def __init__(self, X):
        self.X = X
        self.thread = None

    def __enter__(self):
        X = self.X
        if X.PN.iv[P_ON]:
            X.PN.ctl[C_QUIT] = 0
            self.thread = threading.Thread(target=worker_loop, args=(X.PN, X.WS, X.KW, X.L), daemon=True,
                                           name="wmr-cosim-node-worker")
            self.thread.start()
        return self

    def __exit__(self, *exc):
        if self.thread is not None:
            atomic_quit(self.X.PN.ctl)
            self.thread.join()
            self.thread = None


@njit(**_JIT)
def atomic_quit(ctl):
    atomic_store(ctl, C_QUIT, 1)
