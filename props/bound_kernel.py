"""The hot loop of the PROPS update, fused: one pass over the replay's kept samples per evaluation
of J+ and its gradient (props.bound.BoundData.value_and_grad, i.i.d. batches).

numpy needed a dozen passes over (U, n) temporaries for the same sums, 0.7 ms per evaluation at the
paper's size (U = 6000, n = 4), and an update evaluates 10-15 times on the coordinator's critical
path, beside the workers on the same cores. The numpy expressions stay in props.bound as the
reference (antithetic pairs use them) and the tests hold the two to 1e-12.
"""
from __future__ import annotations

import math

import numba
import numpy as np

_LOG2 = math.log(2.0)
_LX_BIG = 300.0  # as props.bound: above it psi(x) = 2 log x - log 2 to float64 precision


@numba.njit(cache=True, nogil=True)
def psi_sums(xi, log_c, mu, sigma, log_alpha):
    """For x_u = alpha l_u(nu), l_u = exp(log_c_u - |z_u|^2/2 - sum log sigma), z_u = (xi_u - mu)/sigma:
    (sum_u psi(x_u), sum_u x_u psi'(x_u), sum_u x_u psi'(x_u) z_u (n,), sum_u x_u psi'(x_u) z_u^2 (n,))."""
    U, n = xi.shape
    log_norm = 0.0
    for k in range(n):
        log_norm += math.log(sigma[k])
    inv = 1.0 / sigma
    z = np.empty(n)
    gz = np.zeros(n)
    gz2 = np.zeros(n)
    sum_psi = 0.0
    sum_xd = 0.0
    for u in range(U):
        q = 0.0
        for k in range(n):
            zk = (xi[u, k] - mu[k]) * inv[k]
            z[k] = zk
            q += zk * zk
        lx = log_alpha + log_c[u] - 0.5 * q - log_norm
        if lx > _LX_BIG:
            psi = 2.0 * lx - _LOG2
            xd = 2.0
        else:
            x = math.exp(lx)
            p = 1.0 + x * (1.0 + 0.5 * x)
            psi = math.log1p(x * (1.0 + 0.5 * x))
            xd = x * (1.0 + x) / p
        sum_psi += psi
        sum_xd += xd
        for k in range(n):
            gz[k] += xd * z[k]
            gz2[k] += xd * z[k] * z[k]
    return sum_psi, sum_xd, gz, gz2
