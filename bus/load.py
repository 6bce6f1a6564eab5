"""Analytic worst-case bus load, and the consensus limit on the weight-exchange period.

``load_table(n_robots, dt, cfg)`` sums, per frame kind, frames/s x worst-case frame
time (:mod:`bus.timing`), no simulation:

=============  ==========================  ===============================================
kind           frames / s                  size
=============  ==========================  ===============================================
sync           1 / dt                      DBC length of SYNC
command        n / dt                      DBC length of CMD_kk
sensor         n / dt                      DBC length of SENS_kk
weight         n * F / weight_period       64 B; F = worst-case mean frames per exchange
heartbeat      n / heartbeat_period        DBC length of HB_kk
=============  ==========================  ===============================================

With authenticated frames (``mac_bytes`` > 0, :mod:`bus.secoc`) the command frame is
the secured catalog's (16 B: PDU + MAC field) and every weight exchange carries
4 + mac_bytes more stream bytes (freshness + MAC), which the frame counts include.

F is 147 (float16) or 294 (float32) for 2160 x 2 weights; for ``delta`` the worst case
is one float16 key-frame every ``weight_keyframe_every`` exchanges and deltas of
``weight_max_frames`` frames in between (every robot broadcasts once per exchange,
whatever its number of neighbours). The verdict is against 50 % (the usual design
ceiling; vendors quote 70-90 % as hard limits).

Sums for the paper's scenario (3 robots, dt = 2 ms, 1M/5M, BRS): SYNC 4 B 48.6 us,
command 8 B 56.6 us, sensor 32 B 105.6 us -> 26.8 % before any weights; a 64-byte weight
frame is 169.6 us, so one float16 array is 24.9 ms of bus time per robot and three
of them every 0.1 s alone are 74.8 %. At dt = 1 ms the periodic frames alone are
53.5 % (42.4 % at 1M/8M).

Consensus limit (:func:`consensus_period_limit`). The weight law's coupling term is
-rho sum_j a_ij (W_i - W_j). Neighbours' weights arrive every T and are held. Looking at
the consensus part alone, per weight entry, with disagreement vector w over the L robots:

(a) *Sampled coupling* (the whole correction -rho L w(kT) is evaluated when weights are
    exchanged and held for the period, i.e. own and neighbour weights both sampled):
    w((k+1)T) = (I - rho T L) w(kT). L is symmetric with eigenvalues
    0 = lambda_1 < lambda_2 <= ... <= lambda_max (connected graph); the consensus
    direction (lambda_1) is neutral and every error mode is multiplied by
    1 - rho T lambda_k per exchange. It decays iff |1 - rho T lambda_k| < 1 for all k >= 2,
    i.e. exactly

        0 < rho * T * lambda_max < 2,   T < T_max = 2 / (rho * lambda_max),

    and decays without overshoot (all factors > 0) iff rho T lambda_max < 1. For rho = 2
    on the path 1-2-3 (lambda = 0, 1, 3): T_max = 1/3 s; the default T = 0.1 s is 30 % of
    it, all factors positive (0.8, 0.4).

(b) *Own weight integrated continuously* (each node integrates
    W_i' = -rho d_i (W_i - mean of held neighbours) exactly over T, d_i its degree):
    w((k+1)T) = P w(kT), P = E + (I - E) D^-1 A, E = diag(exp(-rho d_i T)). P is
    row-stochastic with a positive diagonal, so on a connected graph its only eigenvalue
    of modulus 1 is the consensus one and every error mode decays, for *any* T > 0:
    this map has no finite stability bound; a long period only slows consensus and makes
    it oscillate (for the path graph the modes are exp(-rho T) and
    exp(-rho T) + exp(-2 rho T) - 1, negative beyond rho T = ln((1 + sqrt 5)/2) = 0.48).

A controller may implement either, so the limit used to reject exchange periods is the
exact bound of (a), which is also sufficient for (b). :func:`held_consensus_matrix`
builds both maps (tests simulate them just below and above the bound).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from .config import BusConfig
from .timing import frame_bits, frame_time
from .weights import worst_case_frames

PAPER_WEIGHTS = 2160 * 2
LIMIT_PCT = 50.0


class LoadRow(NamedTuple):
    kind: str
    frames_per_s: float
    bytes: int
    bits_per_frame: int
    us_per_frame: float
    load_pct: float
    note: str


class LoadTable(NamedTuple):
    n_robots: int
    dt: float
    config: BusConfig
    rows: list[LoadRow]
    total_pct: float
    limit_pct: float
    bus: str = ""  # the bus's name in a topology of several (bus.topology); "" for the one shared bus

    @property
    def fits(self) -> bool:
        return self.total_pct <= self.limit_pct

    def to_dict(self) -> dict:
        return {
            "n_robots": self.n_robots,
            "dt": self.dt,
            "bus": dataclasses.asdict(self.config),
            "rows": [r._asdict() for r in self.rows],
            "total_pct": self.total_pct,
            "limit_pct": self.limit_pct,
            "fits": self.fits,
            "name": self.bus or "bus",
        }

    def format(self) -> str:
        c = self.config
        weights = any(r.kind == "weight" for r in self.rows) or not self.bus  # the one shared bus: always said
        head = (f"{'bus ' + self.bus + ': ' if self.bus else ''}worst-case bus load: {self.n_robots} "
                f"robot{'' if self.n_robots == 1 else 's'}, dt = {self.dt * 1e3:g} ms, "
                f"{c.nominal_bitrate / 1e6:g} Mbit/s / {c.data_bitrate / 1e6:g} Mbit/s"
                f"{' BRS' if c.brs else ' (no BRS)'}"
                + (f", weights {c.weight_encoding} every {c.weight_period:g} s" if weights else ""))
        lines = [head, "",
                 f"{'kind':<10} {'frames/s':>10} {'bytes':>6} {'bits':>6} {'us/frame':>9} {'load %':>8}  note"]
        for r in self.rows:
            lines.append(f"{r.kind:<10} {r.frames_per_s:>10.1f} {r.bytes:>6d} {r.bits_per_frame:>6d} "
                         f"{r.us_per_frame:>9.2f} {r.load_pct:>8.2f}  {r.note}")
        lines.append(f"{'total':<10} {sum(r.frames_per_s for r in self.rows):>10.1f} {'':>6} {'':>6} {'':>9} "
                     f"{self.total_pct:>8.2f}")
        verdict = "fits under" if self.fits else "EXCEEDS"
        lines.append("")
        lines.append(f"verdict: worst case {self.total_pct:.1f} % {verdict} the {self.limit_pct:g} % design limit")
        return "\n".join(lines)


def load_table(n_robots: int, dt: float, cfg: BusConfig | None = None, *, n_weights: int = PAPER_WEIGHTS,
               limit_pct: float = LIMIT_PCT, catalog=None, parity: float = 0.0, mac_bytes: int = 0,
               kinds=None) -> LoadTable:
    """Worst-case load per frame kind (see module docstring). `n_weights` = 0: no weight exchange
    (decentralized or static runs); `parity`: erasure-code parity frames per data frame
    (`bus.fec.parity_count`: ceil(parity * n) more frames per exchange); `mac_bytes` > 0:
    authenticated frames (bus.secoc) with a MAC of that many bytes; `kinds`: only these frame
    kinds (one bus of a topology, bus.topology: a robot's local bus carries sync/command/sensor
    of its one robot, the shared bus weight/heartbeat of all)."""
    cfg = BusConfig() if cfg is None else cfg
    if n_robots < 0 or not (dt > 0 and math.isfinite(dt)):
        raise ValueError("n_robots must be >= 0 and dt > 0")
    if catalog is None:
        from .catalog import Catalog

        catalog = Catalog(secured=mac_bytes > 0)
    prefix = 4 + mac_bytes if mac_bytes > 0 else 0  # bus.secoc: freshness + MAC in front of each weight stream
    nom, dat, brs = cfg.nominal_bitrate, cfg.data_bitrate, cfg.brs

    def row(kind: str, fps: float, nbytes: int, note: str) -> LoadRow:
        t = frame_time(nbytes, nom, dat, True, brs)
        return LoadRow(kind, fps, nbytes, frame_bits(nbytes), t * 1e6, 100.0 * fps * t, note)

    rows = [
        row("sync", 1.0 / dt, catalog.length("sync"), "1 per step"),
        row("command", n_robots / dt, catalog.length("command"),
            f"1 per robot per step{f'; MAC {mac_bytes} B in an 8-byte field' if mac_bytes else ''}"),
        row("sensor", n_robots / dt, catalog.length("sensor"), "1 per robot per step"),
    ]
    if n_robots and n_weights:
        wl = catalog.weight_layout
        mean_f, burst = worst_case_frames(n_weights, cfg.weight_encoding, cfg.weight_keyframe_every,
                                          cfg.weight_max_frames, wl.payload_bytes, prefix)
        t64 = frame_time(wl.length, nom, dat, True, brs)
        if cfg.weight_encoding == "delta":
            d = min(burst, cfg.weight_max_frames) if cfg.weight_max_frames else burst
            note = (f"key-frame {burst} frames every {cfg.weight_keyframe_every} exchanges, "
                    f"deltas <= {d}; burst {burst * t64 * 1e3:.1f} ms/robot")
        else:
            note = f"{burst} frames per exchange; burst {burst * t64 * 1e3:.1f} ms/robot"
        if prefix:
            note += f"; freshness + MAC {prefix} B per exchange"
        if parity > 0:
            mean_f = mean_f + math.ceil(parity * mean_f)
            note += f"; + parity {parity:g}"
        rows.append(row("weight", n_robots * mean_f / cfg.weight_period, wl.length, note))
    if n_robots and cfg.heartbeat_period > 0:
        rows.append(row("heartbeat", n_robots / cfg.heartbeat_period, catalog.length("heartbeat"),
                        f"every {cfg.heartbeat_period:g} s per robot"))
    if kinds is not None:
        rows = [r for r in rows if r.kind in kinds]
    return LoadTable(n_robots, dt, cfg, rows, sum(r.load_pct for r in rows), limit_pct)


# ------------------------------------------------------------------------- consensus
def consensus_period_limit(rho: float, laplacian_eigmax: float) -> float:
    """Largest stable weight-exchange period T_max = 2 / (rho * lambda_max) [s].

    Derivation (details in the module docstring): with the coupling evaluated from the
    values exchanged at t = kT and held over the period, each weight entry's vector w
    over the robots obeys w((k+1)T) = (I - rho T L) w(kT). L = L^T >= 0 has eigenvalues
    0 = lambda_1 < lambda_2 <= ... <= lambda_max on a connected graph; mode k is
    multiplied by 1 - rho T lambda_k per exchange, so every disagreement mode decays iff
    |1 - rho T lambda_k| < 1 for k >= 2, i.e. iff rho T lambda_max < 2 (monotonically iff
    rho T lambda_max < 1). If a node instead integrates its own weight continuously
    against the held neighbour values, the map is row-stochastic with a positive
    diagonal and stable for every T, so this bound is exact for the sampled map and
    sufficient for the other. rho = 2 on the path 1-2-3 (lambda_max = 3): 1/3 s.
    """
    if not (rho > 0 and laplacian_eigmax > 0 and math.isfinite(rho) and math.isfinite(laplacian_eigmax)):
        raise ValueError("rho and laplacian_eigmax must be finite and > 0")
    return 2.0 / (rho * laplacian_eigmax)


def laplacian(adjacency) -> np.ndarray:
    A = np.asarray(adjacency, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or not np.allclose(A, A.T) or (A < 0).any() or np.diag(A).any():
        raise ValueError("adjacency must be a square, symmetric, non-negative matrix with a zero diagonal")
    return np.diag(A.sum(axis=1)) - A


def laplacian_eigmax(adjacency) -> float:
    return float(np.linalg.eigvalsh(laplacian(adjacency)).max())


def held_consensus_matrix(adjacency, rho: float, period: float, own: str = "sampled") -> np.ndarray:
    """One-exchange map w(k+1) = M w(k) of the held consensus: "sampled" (a) or "continuous" (b)."""
    A = np.asarray(adjacency, dtype=float)
    L = laplacian(A)
    if own == "sampled":
        return np.eye(len(A)) - rho * period * L
    if own == "continuous":
        d = A.sum(axis=1)
        if (d == 0).any():
            raise ValueError("every robot needs a neighbour")
        e = np.exp(-rho * d * period)
        return np.diag(e) + ((1.0 - e) / d)[:, None] * A
    raise ValueError("own must be 'sampled' or 'continuous'")


def disagreement_radius(M: np.ndarray) -> float:
    """Spectral radius of M on the disagreement subspace (orthogonal to the all-ones vector)."""
    n = len(M)
    Q = np.linalg.qr(np.column_stack([np.ones(n), np.eye(n)[:, : n - 1]]))[0][:, 1:]
    return float(np.abs(np.linalg.eigvals(Q.T @ M @ Q)).max()) if n > 1 else 0.0


# ------------------------------------------------------------------------- bus-load CLI
