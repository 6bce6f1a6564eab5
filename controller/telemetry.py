"""What one controller step reports: the telemetry vector layout and the barrier exception.

A leaf shared by the numpy step (`adaptive.py`) and the numba kernel (`fast.py`), so that
neither imports the other for it. `tel[TEL_Z]` = (z1, z2, z3,1, z3,2), `tel[TEL_RATIO]` =
|z|/l_e, `tel[TEL_FHAT]` = f^, `tel[TEL_U]` = (u_R, u_L), `tel[TEL_X]` = the NN input X of
(32), `tel[TEL_XV]`/`tel[TEL_DXV]` = xi_v and its derivative, `tel[TEL_XI]` = the measured
xi, `tel[TEL_VR1:TEL_VR2+1]` = varrho, `tel[TEL_BETA]` = beta^, `tel[TEL_X1E]` = x1 error.

A step that raises `BarrierViolation` writes only `tel[TEL_Z]` and `tel[TEL_RATIO]`: the errors
it computed up to the one that reached its barrier (ratio >= 1), NaN past it (z2 and z3 are not
computed beyond the z1 barrier, z3 not beyond z2's: the laws are undefined there); the rest of
tel stays the last completed step's.
"""
from __future__ import annotations

(TEL_Z1, TEL_Z2, TEL_Z31, TEL_Z32, TEL_R1, TEL_R2, TEL_R31, TEL_R32, TEL_FH1, TEL_FH2, TEL_UR, TEL_UL,
 TEL_X0, TEL_X1, TEL_X2, TEL_X3, TEL_X4, TEL_X5, TEL_XV1, TEL_XV2, TEL_DXV1, TEL_DXV2,
 TEL_XI1, TEL_XI2, TEL_VR1, TEL_VR2, TEL_B1, TEL_B2, TEL_X1E) = range(29)
TEL_SIZE = 29
TEL_Z = slice(TEL_Z1, TEL_Z32 + 1)
TEL_RATIO = slice(TEL_R1, TEL_R32 + 1)
TEL_FHAT = slice(TEL_FH1, TEL_FH2 + 1)
TEL_U = slice(TEL_UR, TEL_UL + 1)
TEL_X = slice(TEL_X0, TEL_X5 + 1)
TEL_XV = slice(TEL_XV1, TEL_XV2 + 1)
TEL_DXV = slice(TEL_DXV1, TEL_DXV2 + 1)
TEL_XI = slice(TEL_XI1, TEL_XI2 + 1)
TEL_BETA = slice(TEL_B1, TEL_B2 + 1)


class BarrierViolation(RuntimeError):
    """A tracking error reached its barrier: the BLF laws are undefined beyond it."""
