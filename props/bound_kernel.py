"""The hot loops of the PAC bound, compiled: every per-sample pass over a window's kept samples that
J+ needs (props.bound.BoundData), so that outside them an evaluation costs O(L) Python, not O(U n).

- psi_sums: J+ and its gradient for the PROPS optimizer (one pass per L-BFGS-B evaluation).
- log_l_diag: log l_u(nu) for a diagonal nu, once per candidate of the alpha search.
- psi_sum_at: sum_u psi(alpha l_u) at one or several alphas (each step of the alpha search).

numpy needed a dozen passes over (U, n) temporaries for the same sums (0.7 ms per evaluation at
the paper's size, U = 6000, n = 4), and the alpha search's log density and psi passes were numpy
too: a third of an update and all of a certificate at M = 30000 (bench/bench_bound.py). The
numpy expressions stay in props.bound as the reference (antithetic pairs use them) and the tests
hold the kernels to them within 1e-12.

Threads, and results that do not depend on them. Samples are cut into fixed blocks of BLOCK; each
block's partial sums are taken in sample order by the same compiled loop, and the partials are then
added in block order, one after another. The order of every addition is fixed by U alone, so the
sums are the same to the bit for any number of threads (tests/test_bound_threads.py). For
U <= BLOCK (the paper's window, L = 20 batches of M = 300, is U <= 6000) there is one block and
psi_sums is, to the bit, the single loop it was before (psi_sums_serial).

The blocks go to threads(), set by set_threads (the coordinator's --coordinator-threads): the
calling thread and threads() - 1 helpers of a small pool take runs of blocks until none is
left, each running the block's loop with the GIL released. Plain threads, not numba's parallel
loops (prange): those took ~50 s to compile on a first run here against ~5 s, and their OpenMP
threads spin while they wait, which on 2 cores shared with other work made 2 threads up to 15x
slower than 1 (bench/bench_bound.py, M = 3000); a helper here that waits sleeps, and one that is
descheduled holds up one block, not its share.
"""
from __future__ import annotations

import itertools
import math
import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

_LOG2 = math.log(2.0)
_LX_BIG = 300.0  # as props.bound: above it psi(x) = 2 log x - log 2 to float64 precision

# Samples per block: a constant (never derived from the thread count, which would change the sums).
# 8192 keeps the paper's window in one block (bit-identical to the former single loop), gives 8
# blocks at M = 3000 and 74 at M = 30000 to share among threads, and makes a block's work (0.1-0.2
# ms) large beside the few microseconds of handing it to a thread.
BLOCK = 8192
_MAX_THREADS = 1024  # a sanity cap: more threads than cores only oversubscribe them


def _frozen(*arrays):
    """Read-only views of a kernel's inputs. numba compiles a kernel once per argument type, and an
    array's type includes whether it is writable: the replay hands the kernels frozen arrays, a
    warm-up or a caller fresh ones, and each mix was one more compile of the same loop on a fresh
    host (2-3 versions of each, seconds of a first run). Through these views every caller shares one."""
    views = []
    for a in arrays:
        v = np.asarray(a).view()
        v.flags.writeable = False
        views.append(v)
    return views


# -- threads --------------------------------------------------------------------------------------


def default_threads() -> int:
    """Every core numba sees in this process (NUMBA_NUM_THREADS: the process's CPU affinity unless set)."""
    return max(1, int(numba.config.NUMBA_NUM_THREADS))


_threads = default_threads()
_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def set_threads(n: int | None) -> int:
    """Use n threads (the caller and n - 1 helpers, 1 <= n <= 1024) for the bound's passes over
    more than one block, from every thread of this process; None: default_threads(). Returns the
    count now in force. The results do not depend on it (see the module docstring), only the time."""
    global _threads, _pool
    if n is None:
        n = default_threads()
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not (1 <= int(n) <= _MAX_THREADS):
        raise ValueError(f"threads must be an integer in [1, {_MAX_THREADS}] (this process sees "
                         f"{default_threads()} cores), got {n!r}")
    with _pool_lock:
        if int(n) != _threads and _pool is not None:
            _pool.shutdown(wait=False)  # idle helpers leave; a pass in flight keeps its own
            _pool = None
        _threads = int(n)
    return _threads


def threads() -> int:
    """The number of threads the bound's passes use (set_threads)."""
    return _threads


def _helpers(want: int) -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=want, thread_name_prefix="props-bound")
        return _pool


def _each_block(run_blocks, nb: int) -> None:
    """run_blocks(b0, b1) over blocks 0..nb-1, on the calling thread and up to threads() - 1 helpers;
    runs of blocks are claimed one at a time from a shared counter (atomic under the GIL), so whoever
    is running takes the next one. Each block writes only its own partials, so the schedule cannot
    change a result. A claim is a run of about nb / (4 threads) blocks: claimed one by one, the light
    passes (log l, exp: 30 us a block) spent as long handing blocks out under the GIL as computing
    them, while a quarter of a share still leaves a descheduled helper holding up little."""
    run = max(1, nb // (4 * max(1, _threads)))
    claim = itertools.count(0, run)

    def work():
        for b in iter(claim.__next__, None):
            if b >= nb:
                return
            run_blocks(b, min(b + run, nb))

    extra = min(_threads, nb) - 1
    if extra <= 0:
        work()
        return
    pool = _helpers(_threads - 1)
    helpers = [pool.submit(work) for _ in range(extra)]
    try:
        work()
    finally:
        for h in helpers:
            h.result()


@numba.njit(cache=True, nogil=True)
def n_blocks(U):
    return (U + BLOCK - 1) // BLOCK


# -- J+ and its gradient --------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def psi_sums_serial(xi, log_c, mu, sigma, log_alpha):
    """psi_sums as one loop over all U samples: the kernel as it was before the blocks, unchanged. It
    is what each block runs (on its slices of the samples, so one block is this loop to the bit), and
    the whole-window reference of the tests and of bench/bench_bound.py's "before"."""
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


@numba.njit(cache=True, nogil=True)
def _grad_blocks(xi, log_c, mu, sigma, log_alpha, b0, b1, part_psi, part_xd, part_gz, part_gz2):
    """Blocks b0..b1-1 of psi_sums into their rows of the partials (slices, not index ranges, so that
    the loop is psi_sums_serial itself and knows its indices are in range)."""
    for b in range(b0, b1):
        lo = b * BLOCK
        part_psi[b], part_xd[b], part_gz[b], part_gz2[b] = psi_sums_serial(
            xi[lo:lo + BLOCK], log_c[lo:lo + BLOCK], mu, sigma, log_alpha)


@numba.njit(cache=True, nogil=True)
def _grad_combine(part_psi, part_xd, part_gz, part_gz2):
    """The blocks' partials added in block order (the only cross-block additions)."""
    nb, n = part_gz.shape
    sum_psi = 0.0
    sum_xd = 0.0
    gz = np.zeros(n)
    gz2 = np.zeros(n)
    for b in range(nb):
        sum_psi += part_psi[b]
        sum_xd += part_xd[b]
        for k in range(n):
            gz[k] += part_gz[b, k]
            gz2[k] += part_gz2[b, k]
    return sum_psi, sum_xd, gz, gz2


def psi_sums(xi, log_c, mu, sigma, log_alpha):
    """For x_u = alpha l_u(nu), l_u = exp(log_c_u - |z_u|^2/2 - sum log sigma), z_u = (xi_u - mu)/sigma:
    (sum_u psi(x_u), sum_u x_u psi'(x_u), sum_u x_u psi'(x_u) z_u (n,), sum_u x_u psi'(x_u) z_u^2 (n,)).

    xi: (U, n) C-contiguous float64, log_c: (U,), mu, sigma: (n,), log_alpha: float."""
    xi, log_c, mu, sigma = _frozen(xi, log_c, mu, sigma)
    U, n = xi.shape
    if U <= BLOCK:
        return psi_sums_serial(xi, log_c, mu, sigma, log_alpha)
    nb = n_blocks(U)
    part_psi, part_xd, part_gz, part_gz2 = np.zeros(nb), np.zeros(nb), np.zeros((nb, n)), np.zeros((nb, n))
    if _threads <= 1:
        _grad_blocks(xi, log_c, mu, sigma, log_alpha, 0, nb, part_psi, part_xd, part_gz, part_gz2)
    else:
        _each_block(lambda b0, b1: _grad_blocks(xi, log_c, mu, sigma, log_alpha, b0, b1,
                                           part_psi, part_xd, part_gz, part_gz2), nb)
    return _grad_combine(part_psi, part_xd, part_gz, part_gz2)


# -- log l for a candidate nu (elementwise: no order to fix) -----------------------------------------

@numba.njit(cache=True, nogil=True)
def _log_l_rows(xi, log_c, mu, inv, log_norm, out):
    U, n = xi.shape
    for u in range(U):
        q = 0.0
        for k in range(n):
            zk = (xi[u, k] - mu[k]) * inv[k]
            q += zk * zk
        out[u] = log_c[u] - 0.5 * q - log_norm


@numba.njit(cache=True, nogil=True)
def _log_l_blocks(xi, log_c, mu, sigma, b0, b1, out):
    inv = 1.0 / sigma
    log_norm = 0.0
    for k in range(sigma.shape[0]):
        log_norm += math.log(sigma[k])
    for b in range(b0, b1):
        lo = b * BLOCK
        _log_l_rows(xi[lo:lo + BLOCK], log_c[lo:lo + BLOCK], mu, inv, log_norm, out[lo:lo + BLOCK])


def log_l_diag(xi, log_c, mu, sigma):
    """log_c_u - |z_u|^2/2 - sum log sigma for every sample, z_u = (xi_u - mu)/sigma: (U,).
    (log l_u(nu) of props.bound, whose log_c carries the -n/2 log(2 pi) of the density.)"""
    xi, log_c, mu, sigma = _frozen(xi, log_c, mu, sigma)
    out = np.empty(xi.shape[0])
    nb = n_blocks(xi.shape[0])
    if _threads <= 1 or nb <= 1:
        _log_l_blocks(xi, log_c, mu, sigma, 0, nb, out)
    else:
        _each_block(lambda b0, b1: _log_l_blocks(xi, log_c, mu, sigma, b0, b1, out), nb)
    return out


@numba.njit(cache=True, nogil=True)
def _exp_blocks(a, b0, b1, out):
    for b in range(b0, b1):
        for u in range(b * BLOCK, min((b + 1) * BLOCK, a.shape[0])):
            out[u] = math.exp(a[u])


def exp_blocked(a):
    """exp(a) elementwise (U,), over the blocks and threads of the other passes: numpy's exp runs on
    one core (6 ms for the 600,000 samples of L = 20, M = 30000, a serial part of every alpha search
    that kept 2 threads from 2x). libm's exp, as numpy's where it has no AVX-512 loop; overflow gives
    inf and underflow 0 without a warning (the callers never use those entries)."""
    (a,) = _frozen(a)
    out = np.empty(a.shape[0])
    nb = n_blocks(a.shape[0])
    if _threads <= 1 or nb <= 1:
        _exp_blocks(a, 0, nb, out)
    else:
        _each_block(lambda b0, b1: _exp_blocks(a, b0, b1, out), nb)
    return out


# -- sum of psi at given alphas ---------------------------------------------------------------------

_TINY = 2.2250738585072014e-308  # the smallest normal float64: below it l = exp(log l) has lost digits


@numba.njit(cache=True, nogil=True)
def _psi_block(log_l, l, log_alphas, out):
    """out[g] = sum_u psi(alpha_g l_u) over the block (log_l, l: its slices), in sample order.

    x = alpha l_u is a product (l = exp(log l) is taken once per candidate nu, by numpy's vectorized
    exp, not once per alpha: that exp was a third of this loop), or exp(log alpha + log l_u) where
    l_u or alpha is not a normal float64 (overflow, underflow)."""
    for g in range(log_alphas.shape[0]):
        la = log_alphas[g]
        a = math.exp(la)
        scaled = a >= _TINY and a < math.inf
        s = 0.0
        for u in range(log_l.shape[0]):
            lx = la + log_l[u]
            if lx > _LX_BIG:
                s += 2.0 * lx - _LOG2
            else:
                lu = l[u]
                x = a * lu if scaled and lu >= _TINY and lu < math.inf else math.exp(lx)
                s += math.log1p(x * (1.0 + 0.5 * x))
        out[g] = s


@numba.njit(cache=True, nogil=True)
def _psi_blocks(log_l, l, log_alphas, b0, b1, part):
    for b in range(b0, b1):
        lo = b * BLOCK
        _psi_block(log_l[lo:lo + BLOCK], l[lo:lo + BLOCK], log_alphas, part[b])


@numba.njit(cache=True, nogil=True)
def _psi_combine(part):
    nb, G = part.shape
    out = np.zeros(G)
    for b in range(nb):
        for g in range(G):
            out[g] += part[b, g]
    return out


def psi_sum_at(log_l, l, log_alphas):
    """sum_u psi(alpha_g l_u) for each alpha_g: log_l (U,) C-contiguous float64 (entries may be
    -inf), l = exp(log_l) (U,) (its overflowed or subnormal entries are not used), log_alphas (G,)
    float64 -> (G,)."""
    log_l, l, log_alphas = _frozen(log_l, l, log_alphas)
    nb = n_blocks(log_l.shape[0])
    part = np.zeros((nb, log_alphas.shape[0]))
    if _threads <= 1 or nb <= 1:
        _psi_blocks(log_l, l, log_alphas, 0, nb, part)
    else:
        _each_block(lambda b0, b1: _psi_blocks(log_l, l, log_alphas, b0, b1, part), nb)
    return _psi_combine(part)


@numba.njit(cache=True, nogil=True)
def _alpha_block(log_l, l, la, out):
    """out = (sum psi(x_u), sum x_u psi'(x_u), sum x_u^2 psi''(x_u)) over the block, x_u = alpha l_u:
    J+ and its first two derivatives in log alpha at one alpha, in one pass (best_log_alpha's Newton
    steps). psi' = (1 + x)/q, psi'' = -(x + x^2/2)/q^2 with q = 1 + x + x^2/2, written through
    r = x/q so nothing overflows below _LX_BIG and no difference cancels at small x; above it
    psi = 2 log x - log 2 exactly as _psi_block."""
    a = math.exp(la)
    scaled = a >= _TINY and a < math.inf
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for u in range(log_l.shape[0]):
        lx = la + log_l[u]
        if lx > _LX_BIG:
            s0 += 2.0 * lx - _LOG2
            s1 += 2.0
            s2 -= 2.0
        else:
            lu = l[u]
            x = a * lu if scaled and lu >= _TINY and lu < math.inf else math.exp(lx)
            q1 = x * (1.0 + 0.5 * x)
            s0 += math.log1p(q1)
            r = x / (1.0 + q1)
            s1 += r * (1.0 + x)
            s2 -= r * r * q1  # x^2 psi'' = -(x/q)^2 (x + x^2/2): products only (x - r cancelled at small x)
    out[0] = s0
    out[1] = s1
    out[2] = s2


@numba.njit(cache=True, nogil=True)
def _alpha_blocks(log_l, l, la, b0, b1, part):
    for b in range(b0, b1):
        lo = b * BLOCK
        _alpha_block(log_l[lo:lo + BLOCK], l[lo:lo + BLOCK], la, part[b])


def psi_derivs_at(log_l, l, log_alpha: float) -> np.ndarray:
    """(sum_u psi(x_u), sum_u x_u psi'(x_u), sum_u x_u^2 psi''(x_u)) at x_u = alpha l_u: (3,), summed
    over the fixed blocks like psi_sum_at (the same value whatever the thread count)."""
    log_l, l = _frozen(log_l, l)
    nb = n_blocks(log_l.shape[0])
    part = np.zeros((nb, 3))
    if _threads <= 1 or nb <= 1:
        _alpha_blocks(log_l, l, float(log_alpha), 0, nb, part)
    else:
        _each_block(lambda b0, b1: _alpha_blocks(log_l, l, float(log_alpha), b0, b1, part), nb)
    return part.sum(axis=0)


def warm_up(blocked: bool = True) -> None:
    """Load every kernel now from numba's cache (or compile it, 3-6 s on the first run of an install),
    and start the helper threads, so that the first update and certificate pay for neither. Without
    `blocked`, the gradient over several blocks (psi_sums beyond BLOCK samples) is left to its first use."""
    xi, c, mu, s = _frozen(np.zeros((1, 1)), np.zeros(1), np.zeros(1), np.ones(1))
    psi_sums(xi, c, mu, s, 0.0)  # one block: psi_sums_serial
    psi_sums(xi[:0], c[:0], mu, s, 0.0)
    if blocked:
        part, part_n = np.zeros(1), np.zeros((1, 1))  # as psi_sums's partials (writable)
        _grad_blocks(xi, c, mu, s, 0.0, 0, 0, part, part.copy(), part_n, part_n.copy())
        _grad_combine(part, part.copy(), part_n, part_n.copy())
    log_l_diag(xi, c, mu, s)
    exp_blocked(c)
    psi_sum_at(c, s, c)
    psi_derivs_at(c, s, 0.0)
    if _threads > 1:
        _each_block(lambda b0, b1: None, _threads)
