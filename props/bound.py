"""The PAC bound of the seed paper (eq. 5, after Kobilarov 2015) on the expected cost of a policy.

Over the replay's L batches (batch i: M_i samples xi_ij ~ nu_i, costs 0 <= J_ij <= b_i):

    l_ij(nu)  = J_ij pi(xi_ij | nu) / pi(xi_ij | nu_i)
    psi(x)    = log(1 + x + x^2 / 2)
    J+(nu, a) = 1/(a N) sum_ij psi(a l_ij) + a/(2N) sum_i M_i b_i^2 exp(D2(nu || nu_i)) + log(1/delta)/(a N)

with N = sum_i M_i. With every M_i = M this is eq. (5) exactly (N = L M, the middle term
a/(2L) sum_i b_i^2 exp(D2_i)); unequal batches keep the same Chernoff argument with each batch's
variance term weighted by its size. For nu and a fixed before the data, J(nu) <= J+(nu, a) with
probability >= 1 - delta.

Choices made here (docs/algorithms.md, "The bound"):
- float64, in log space: log x = log a + log J + log pi_nu - log pi_i, psi from exp(log x) (its
  asymptote beyond x = e^300), and the variance term as logsumexp of log(M_i b_i^2) + D2_i, so
  nothing overflows before the bound itself would exceed float64.
- Every pass over the window's samples (J+ and its gradient, log l of a candidate, psi at the alphas
  of the search) is a compiled kernel (props/bound_kernel.py), over fixed blocks of samples summed
  in a fixed order, so the thread count (set_threads) changes the time, never the bits.
- "Undefined" is a value, not an exception: `BoundResult(value=None, reason=...)` when the replay is
  empty or D2(nu || nu_i) is infinite for some batch in the window (nu outside the domain).
- Antithetic batches (PGPE: rows 2k, 2k+1 = mu +- e_k) are not i.i.d. samples, so each pair counts as
  ONE sample whose importance-weighted cost is the pair mean (l_+ + l_-)/2: it has mean J(nu) and
  second moment <= b^2 exp(D2) (Jensen), which is all the theorem uses. Such a batch has M_i = M/2.
- Best alpha: J+(a) = Jhat_a + A a + C / a with Jhat_a decreasing in a, so its minimiser lies in
  [a0, 2 N J+(a0) / S] where a0 = sqrt(2 log(1/delta) / S) minimises A a + C / a (the closed-form
  seed, S = sum_i M_i b_i^2 exp(D2_i)); a log-spaced grid on that bracket, then a bounded Brent
  search on log a around the best grid point.
- The collision bound is the same bound with J = 1{collision} and b = 1.
- `inrun_bound` claims the cost bound and the collision bound JOINTLY, so each uses delta / 2 (union
  bound); `joint=False` gives two separate claims at delta each.

Minimising over alpha (and over nu, as PROPS does) on the same data makes the certificate an
empirical one, as in the paper: the theorem is for (nu, alpha) fixed before the data.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar, root_scalar
from scipy.special import logsumexp

from . import bound_kernel
from .bound_kernel import log_l_diag, psi_derivs_at, psi_sum_at, psi_sums, set_threads, threads  # noqa: F401 (API)
from .policy import DomainError, GaussianPolicy, d2_diag, d2_full
from .replay import Batch, Replay
from .sampling import SamplingPlan

KINDS = ("cost", "collision")

_LOG2 = float(np.log(2.0))
_LOG2PI = float(np.log(2.0 * np.pi))
# Beyond this log-value the optimizer's variance term continues linearly (C1), so L-BFGS-B sees
# a large finite value with a descent direction, never inf; the reported bound never uses it.
_LOG_EXTEND = 60.0
_ALPHA_GRID = 24
_HINT_HALF_WIDTH = 1.0  # the bracket around a hinted log alpha


@dataclass(frozen=True)
class BoundResult:
    """A PAC upper bound, or why there is none.

    value: the bound (same units as the cost; a probability for the collision bound), or None when
    undefined. alpha: the alpha it was evaluated at (None when undefined). reason: None when
    defined, otherwise a sentence saying why not. delta: the confidence parameter it holds at.
    kind: "cost" or "collision".
    """

    value: float | None
    alpha: float | None
    reason: str | None = None
    delta: float | None = None
    kind: str = "cost"

    def __post_init__(self) -> None:
        if (self.value is None) == (self.reason is None):
            raise ValueError("BoundResult: exactly one of value and reason must be set")
        if self.value is not None:
            object.__setattr__(self, "value", float(self.value))
        if self.alpha is not None:
            object.__setattr__(self, "alpha", float(self.alpha))

    @property
    def defined(self) -> bool:
        return self.value is not None

    def to_dict(self) -> dict:
        """JSON-able: value and alpha are floats or None."""
        return {"value": self.value, "alpha": self.alpha, "reason": self.reason, "delta": self.delta, "kind": self.kind}


# Above this log x, x^2 would overflow float64; there psi(x) = 2 log x - log 2 + log1p(2/x + 2/x^2)
# and the log1p term (< 1e-130) is below float64's resolution, so the asymptote is exact.
_LX_BIG = 300.0


def _psi_log(lx: np.ndarray) -> np.ndarray:
    """psi(x) = log(1 + x + x^2/2) from lx = log x (lx may be -inf).

    One exp and one log1p per element (both vectorized by numpy): the bound's alpha search
    evaluates this on (grid, units) arrays, and two nested logaddexp were 2-4x slower."""
    lx = np.asarray(lx, dtype=np.float64)
    x = np.exp(np.minimum(lx, _LX_BIG))
    return np.where(lx > _LX_BIG, 2.0 * lx - _LOG2, np.log1p(x * (1.0 + 0.5 * x)))


def _x_dpsi(lx: np.ndarray) -> np.ndarray:
    """x psi'(x) = (x + x^2) / (1 + x + x^2/2), in [0, 2), from lx = log x."""
    lx = np.asarray(lx, dtype=np.float64)
    x = np.exp(np.minimum(lx, _LX_BIG))
    return np.where(lx > _LX_BIG, 2.0, x * (1.0 + x) / (1.0 + x * (1.0 + 0.5 * x)))


def warm_up(window: int | None = None) -> None:
    """Load the compiled J+ kernels now (numba's cache), for the argument types a run passes them, and
    start the helper threads, so that the first update does not pay for them: the coordinator calls
    this while its first batch is simulated (after set_threads). `window`: the most samples the
    run's window holds (L M), None if not known; a window of one block never takes the blocked
    gradient, whose compile (2-3 s on a fresh host) is then left out."""
    blocked = window is None or window > bound_kernel.BLOCK
    bound_kernel.warm_up(blocked)
    plan = SamplingPlan(np.zeros(1), np.ones(1))
    m = bound_kernel.BLOCK + 1 if blocked else 2  # two blocks: the blocked paths too
    xi = np.linspace(-1.0, 1.0, m)[:, None]
    data = BoundData(Replay(1).push(Batch(plan, xi, np.full(m, 0.5), np.zeros(m, bool), 1.0)), "cost")
    data.value_and_grad(np.zeros(1), np.ones(1), 0.0, 1.0)
    pac_bound(plan, data, 0.05)


def _as_plan(policy: GaussianPolicy | SamplingPlan) -> SamplingPlan:
    if isinstance(policy, GaussianPolicy):
        return policy.to_plan()
    if isinstance(policy, SamplingPlan):
        return policy
    raise TypeError(f"policy must be a GaussianPolicy or SamplingPlan, got {type(policy).__name__}")


def exp_l(log_l: np.ndarray) -> np.ndarray:
    """l = exp(log l), once per candidate nu for all the alphas evaluated at it (an overflow to inf or
    an underflow is expected and not used: psi_sum_at falls back on exp(log alpha + log l) there).
    Blocked over the coordinator's threads like the passes that use it."""
    return bound_kernel.exp_blocked(np.ascontiguousarray(log_l, dtype=np.float64))


def _check_delta(delta: float) -> float:
    delta = float(delta)
    if not (0.0 < delta < 1.0):
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    return delta


# Per batch and kind, the terms a window's BoundData concatenates: a batch stays in L windows and
# is certified and optimized over at every iteration, so they are computed once (weakly held: they
# go with the batch).
_TERMS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _batch_terms(batch, kind: str):
    """(xi (k, n), log_c (k,), unit (k,) within the batch, M_i in units, b_i) of the batch's samples
    with J > 0: log_c = log(J / unit size) - log pi_i(xi) - n/2 log(2 pi)."""
    cached = _TERMS.setdefault(batch, {})
    if kind not in cached:
        if kind == "cost":
            cost, b = batch.costs, batch.b
        else:
            cost, b = batch.collided.astype(np.float64), 1.0
        m = batch.M
        if batch.plan.antithetic:
            unit = np.arange(m) // 2
            size = np.where(unit < m // 2, 2.0, 1.0)
            m_units = (m + 1) // 2
        else:
            unit = np.arange(m)
            size = np.ones(m)
            m_units = m
        keep = cost > 0
        log_pi_i = batch.log_pdf_own[keep] + 0.5 * batch.n * _LOG2PI
        cached[kind] = (batch.xi[keep], np.log(cost[keep] / size[keep]) - log_pi_i, unit[keep], m_units, float(b))
    return cached[kind]


class BoundData:
    """The replay prepared once for many evaluations of J+ (the PROPS optimizer, the alpha search).

    Only samples with J > 0 are kept (a zero cost contributes psi(0) = 0), but N counts every unit.
    A unit is one i.i.d. sample, or an antithetic pair averaged (see the module docstring).

    xi: (S, n) kept samples. log_c: (S,) log(J / unit size) - log pi_i(xi) - n/2 log(2 pi), so that
    log l = log_c + [log pi_nu(xi) + n/2 log(2 pi)]. starts: (U,) first member of each kept unit
    (None when each unit has one kept member). unit: (S,) unit of each member.
    log_mb2: (L,) log(M_i b_i^2), M_i in units. b: (L,) the b_i used (1 for collisions). mu_i, sigma_i: (L, n) for diagonal batch plans (else None).

    Read-only once built (window_data shares one between the update and the certificate). Every
    per-sample pass of an evaluation runs in props/bound_kernel.py; what is left here is O(L n).
    """

    def __init__(self, replay: Replay, kind: str = "cost") -> None:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if not isinstance(replay, Replay):
            raise TypeError(f"replay must be a Replay, got {type(replay).__name__}")
        self.kind = kind
        self.L = len(replay)
        self.n = replay.n
        self.plans = [batch.plan for batch in replay]
        xs, cs, units, log_mb2, bs = [], [], [], [], []
        n_units = 0
        grouped = False
        for batch in replay:
            xi, log_c, unit, m_units, b = _batch_terms(batch, kind)
            if unit.size:
                xs.append(xi)
                cs.append(log_c)
                units.append((n_units, unit))
                grouped = grouped or batch.plan.antithetic
            n_units += m_units
            log_mb2.append(np.log(m_units) + 2.0 * np.log(b))
            bs.append(b)
        self.N = n_units
        self.log_mb2 = np.array(log_mb2)
        self.b = np.array(bs)
        n = self.n or 0
        self.xi = np.ascontiguousarray(np.concatenate(xs) if xs else np.empty((0, n)))
        self.log_c = np.ascontiguousarray(np.concatenate(cs) if cs else np.empty(0))
        self.starts = None
        self.unit = None
        if grouped:  # only antithetic pairs need the units (an i.i.d. window skips stacking them)
            unit = np.concatenate([first + u for first, u in units])
            new = np.r_[True, unit[1:] != unit[:-1]]
            if not np.all(new):
                self.starts = np.flatnonzero(new)
                self.unit = np.cumsum(new) - 1
        self.diagonal = all(p.is_diagonal for p in self.plans)
        if self.diagonal and self.plans:
            self.mu_i = np.stack([p.mu for p in self.plans])
            self.sigma_i = np.stack([p.factor for p in self.plans])
        else:
            self.mu_i = self.sigma_i = None
        for arr in (self.log_mb2, self.b, self.xi, self.log_c, self.starts, self.unit, self.mu_i, self.sigma_i):
            if arr is not None:
                arr.setflags(write=False)

    # -- pieces of J+ -----------------------------------------------------------------------------

    def log_l(self, plan: SamplingPlan) -> np.ndarray:
        """log l_u(nu) for every kept unit: (U,). One compiled pass for a diagonal nu."""
        if not self.xi.shape[0]:
            t = self.log_c
        elif plan.is_diagonal:
            t = log_l_diag(self.xi, self.log_c, plan.mu, plan.factor)
        else:
            t = self.log_c + plan.log_pdf(self.xi) + 0.5 * self.n * _LOG2PI
        return t if self.starts is None else np.logaddexp.reduceat(t, self.starts)

    def d2(self, plan: SamplingPlan) -> tuple[np.ndarray, str | None]:
        """(D2(nu || nu_i) for each batch (L,), reason or None): reason says where the domain fails."""
        if plan.is_diagonal and self.diagonal:
            d2, ok = d2_diag(plan.mu, plan.factor, self.mu_i, self.sigma_i)
            if not np.all(ok):
                i = int(np.flatnonzero(~ok)[0])
                u = 2.0 * self.sigma_i[i] ** 2 - plan.factor**2
                k = int(np.argmin(u))
                return d2, (
                    f"D2(nu || nu_i) is infinite for batch {i} of {self.L} in the window: "
                    f"2 sigma_i^2 - sigma^2 = {u[k]:.4g} <= 0 at coordinate {k} "
                    f"(sigma = {plan.factor[k]:.4g} >= sqrt(2) sigma_i = {np.sqrt(2.0) * self.sigma_i[i, k]:.4g})"
                )
            return d2, None
        d2 = np.array([d2_full(plan.mu, plan.covariance, p.mu, p.covariance) for p in self.plans])
        if not np.all(np.isfinite(d2)):
            i = int(np.flatnonzero(~np.isfinite(d2))[0])
            return d2, f"D2(nu || nu_i) is infinite for batch {i} of {self.L} in the window: 2 S_i - S is not positive definite"
        return d2, None

    def value(self, log_l: np.ndarray, log_s: float, log_alpha, log_inv_delta: float, l: np.ndarray | None = None):
        """J+ at log alpha (scalar or (G,)) from log l (U,) and log_s = log sum_i M_i b_i^2 exp(D2_i).
        The sums of psi over U take one compiled pass for all G alphas (psi_sum_at). l: exp(log l),
        when the caller evaluates many alphas at the same nu (best_log_alpha computes it once)."""
        la = np.asarray(log_alpha, dtype=np.float64)
        log_l = np.ascontiguousarray(log_l, dtype=np.float64)
        if l is None:
            l = exp_l(log_l)
        psi = psi_sum_at(log_l, l, la.reshape(-1)).reshape(la.shape)
        return (psi + log_inv_delta) / (np.exp(la) * self.N) + np.exp(la + log_s - np.log(2.0 * self.N))

    # -- analytic gradient (diagonal policy and diagonal batch plans) ---------------------------

    def value_and_grad(self, mu, sigma, log_alpha: float, log_inv_delta: float, extend: bool = False):
        """(J+, dJ+/dmu (n,), dJ+/dlog sigma (n,), dJ+/dlog alpha) for a diagonal nu inside the domain.

        The seed paper's section III-A gradients, with x = a l_u, w_u = psi'(x) l_u / N:
            dJ+/dmu        = sum_u w_u d log l_u/dmu        + a/(2N) sum_i M_i b_i^2 e^D2_i * 2 Delta_i / u_i
            dJ+/dlog sigma = sum_u w_u d log l_u/dlog sigma + a/(2N) sum_i M_i b_i^2 e^D2_i * (2 Delta_i^2 s/u_i^2 + s/u_i - 1)
            dJ+/dlog a     = sum_u w_u - 1/(aN) sum_u psi(x) + a/(2N) sum_i M_i b_i^2 e^D2_i - log(1/delta)/(aN)
        where d log l/dmu = (xi - mu)/sigma^2 and d log l/dlog sigma = ((xi - mu)/sigma)^2 - 1 (for a
        pair, the members' scores weighted by their share of l_u). extend=True continues the variance
        term linearly in its log beyond exp(60) so the optimizer never sees inf (not for reporting).
        """
        if not self.diagonal:
            raise ValueError("value_and_grad needs diagonal batch plans (the PROPS update is for diagonal policies)")
        mu = np.asarray(mu, dtype=np.float64)
        sigma = np.asarray(sigma, dtype=np.float64)
        alpha = float(np.exp(log_alpha))
        aN = alpha * self.N
        log_sigma = np.log(sigma)
        s = sigma * sigma
        if self.starts is None and self.xi.shape[0]:
            # i.i.d. samples: the fused loop (props/bound_kernel.py), same sums as the lines below.
            sum_psi, sum_xd, gz, gz2 = psi_sums(self.xi, self.log_c, mu, sigma, float(log_alpha))
            sum_w = sum_xd / aN
            g_mu = gz / (aN * sigma)
            g_ls = gz2 / aN - sum_w
        else:
            z = (self.xi - mu) / sigma
            z2 = z * z
            t = self.log_c - 0.5 * z2.sum(axis=1) - log_sigma.sum()
            log_l = t if self.starts is None else np.logaddexp.reduceat(t, self.starts)
            lx = log_alpha + log_l
            psi = _psi_log(lx)
            w_u = _x_dpsi(lx) / aN
            w = w_u if self.starts is None else w_u[self.unit] * np.exp(t - log_l[self.unit])
            sum_psi, sum_w = float(psi.sum()), float(w_u.sum())
            # einsum, not @: a BLAS gemv here is multi-threaded by OpenBLAS, and on a loaded machine its
            # spinning threads made the whole update 5x slower (bench/bench_props_update.py).
            g_mu = np.einsum("s,sk->k", w, z) / sigma
            g_ls = np.einsum("s,sk->k", w, z2) - w.sum()
        # Variance term, per batch: a/(2N) M_i b_i^2 exp(D2_i).
        u = 2.0 * self.sigma_i**2 - s
        delta = mu - self.mu_i
        d2 = np.sum(delta**2 / u + 2.0 * np.log(self.sigma_i) - log_sigma - 0.5 * np.log(u), axis=1)
        log_term = log_alpha + self.log_mb2 + d2 - np.log(2.0 * self.N)
        if extend:
            coef = np.exp(np.minimum(log_term, _LOG_EXTEND))
            term = coef * (1.0 + np.maximum(log_term - _LOG_EXTEND, 0.0))
        else:
            coef = term = np.exp(log_term)
        value = (sum_psi + log_inv_delta) / aN + term.sum()
        g_mu = g_mu + np.einsum("i,ik->k", coef, 2.0 * delta / u)
        g_ls = g_ls + np.einsum("i,ik->k", coef, 2.0 * delta**2 * s / u**2 + s / u - 1.0)
        g_la = sum_w - (sum_psi + log_inv_delta) / aN + coef.sum()
        return float(value), g_mu, g_ls, float(g_la)


# The last window's BoundData per kind, with the batches it was built from: the update (its window)
# and the certificate (the same batches) share the cost one instead of stacking the samples twice.
# One slot per kind, so it holds at most one window's arrays beyond what the replay holds.
_WINDOWS: dict[str, tuple[tuple, BoundData]] = {}


def window_data(replay: Replay, kind: str = "cost") -> BoundData:
    """BoundData(replay, kind), reused while the replay holds the very same batches (by identity:
    an audited batch is a new object, hence new data)."""
    if not isinstance(replay, Replay):
        raise TypeError(f"replay must be a Replay, got {type(replay).__name__}")
    batches = replay.batches
    hit = _WINDOWS.get(kind)
    if hit is not None and len(hit[0]) == len(batches) and all(a is b for a, b in zip(hit[0], batches)):
        return hit[1]
    data = BoundData(replay, kind)
    _WINDOWS[kind] = (batches, data)
    return data


def clear_window_cache() -> None:
    """Forget the shared window data (benchmarks measure a cold window with it)."""
    _WINDOWS.clear()


def _prepare(policy, replay: Replay, delta: float, kind: str):
    """(plan, data, log l, log S, undefined BoundResult or None)."""
    plan = _as_plan(policy)
    delta = _check_delta(delta)
    data = replay if isinstance(replay, BoundData) else window_data(replay, kind)
    if data.L == 0:
        return plan, data, None, None, BoundResult(None, None, "the replay is empty: no data to bound with", delta, data.kind)
    if plan.n != data.n:
        raise ValueError(f"policy has n = {plan.n} but the replay's batches have n = {data.n}")
    d2, reason = data.d2(plan)
    if reason is not None:
        return plan, data, None, None, BoundResult(None, None, reason, delta, data.kind)
    log_s = float(logsumexp(data.log_mb2 + d2))
    return plan, data, data.log_l(plan), log_s, None


def _finish(value: float, alpha: float, delta: float, kind: str) -> BoundResult:
    if not np.isfinite(value):
        return BoundResult(None, None, f"the bound exceeds the float64 range (alpha = {alpha:.3g})", delta, kind)
    return BoundResult(value, alpha, None, delta, kind)


def seed_alpha(log_s: float, delta: float) -> float:
    """a0 = sqrt(2 log(1/delta) / S), S = sum_i M_i b_i^2 exp(D2_i): the minimiser when psi(x) ~ x."""
    return float(np.exp(0.5 * (np.log(2.0 * np.log(1.0 / delta)) - log_s)))


def _newton_log_alpha(data: BoundData, log_l: np.ndarray, l: np.ndarray, log_s: float, c: float, t0: float,
                      a: float, b: float) -> tuple[float, float] | None:
    """(t*, J+(t0)) for the stationary point t* of J+ in t = log alpha reached by Newton's method from
    t0, or None when it leaves [a, b], does not converge, or is not a minimum (g' <= 0). With
    A, B, C = sum psi, sum x psi', sum x^2 psi'' (x = e^t l_u; psi_derivs_at, one pass):
        J(t)   = (A + c) e^-t / N + e^t S / (2N)
        g(t)   = J'(t) = (B - A - c) e^-t / N + e^t S / (2N)
        g'(t)  = (C - B + A + c) e^-t / N + e^t S / (2N)   (dB/dt = B + C)
    From a hint near the optimum it converges in 3-5 passes where the bounded Brent search took
    about 17 (measured on a car-sized window: bench/bench_bound.py)."""
    N, log_half_s = data.N, float(log_s - np.log(2.0 * data.N))
    seen = []  # (J, g') at each point evaluated, in order: the first is t0's

    def g(t: float):
        if not a - 1.0 <= t <= b + 1.0:  # a step far out of the bracket: Newton has failed here
            raise ArithmeticError(f"log alpha {t} left [{a - 1.0}, {b + 1.0}]")
        A, B, C = psi_derivs_at(log_l, l, t)
        ei, var = math.exp(-t) / N, math.exp(t + log_half_s)  # e^t S / (2N) in one exponent (S may overflow)
        seen.append(((A + c) * ei + var, (C - B + A + c) * ei + var))
        return (B - A - c) * ei + var, seen[-1][1]

    try:
        res = root_scalar(g, x0=t0, fprime=True, method="newton", xtol=1e-10, rtol=1e-12, maxiter=20)
    except (ArithmeticError, RuntimeError, ValueError):
        return None
    t = float(res.root)
    if not (res.converged and np.isfinite(t) and a <= t <= b):
        return None
    # The curvature at the last point evaluated (the root is one step of < 1e-10 beyond it; no pass
    # more): a maximum or an inflection is not ours.
    if seen[-1][1] <= 0:
        return None
    return t, seen[0][0]


def best_log_alpha(data: BoundData, log_l: np.ndarray, log_s: float, delta: float,
                   hint: float | None = None) -> tuple[float, float]:
    """(log alpha*, J+ at it) for fixed nu: grid on the bracket [a0, 2 N J+(a0) / S], then Brent.

    hint: a log alpha believed near the optimum (the optimizer's own, or the last iteration's). Then
    Newton's method on J+'s derivative runs from it first (_newton_log_alpha: 3-5 passes over the
    samples), Brent on [hint - 1, hint + 1] when Newton fails, and the grid only when the minimum
    found there sits on that bracket's edge (about 45 evaluations in all)."""
    c = float(np.log(1.0 / delta))
    log_l = np.ascontiguousarray(log_l, dtype=np.float64)
    l = exp_l(log_l)
    lo = float(np.log(seed_alpha(log_s, delta)))
    j0 = float(data.value(log_l, log_s, lo, c, l))
    # In logs: 2 N J+(a0) overflows float64 when J+(a0) is finite but near its top (a policy far
    # from the window), and an infinite bracket would crash the search instead of giving a value.
    hi = float(np.log(2.0 * data.N) + np.log(j0) - log_s) if np.isfinite(j0) else lo
    if not hi > lo + 1e-9:
        return lo, j0
    value = lambda la: float(data.value(log_l, log_s, la, c, l))  # noqa: E731
    if hint is not None and np.isfinite(hint):
        a, b = max(lo, hint - _HINT_HALF_WIDTH), min(hi, hint + _HINT_HALF_WIDTH)
        start = min(max(float(hint), a), b)  # the hint, or the nearest end of the bracket when it lies beyond
        found = _newton_log_alpha(data, log_l, l, log_s, c, start, a, b) if b > a + 1e-9 else None
        if found is not None:
            # The value is J+ as every other evaluation computes it (psi_sum_at), not the Newton sums.
            t, at_start = found
            j = value(t)
            return (t, j) if j <= at_start else (start, value(start))
        if b > a + 1e-9:
            res = minimize_scalar(value, bounds=(a, b), method="bounded", options={"xatol": 1e-7})
            edge = 1e-4 * (b - a)
            interior = (res.x > a + edge or a <= lo) and (res.x < b - edge or b >= hi)
            if interior and np.isfinite(res.fun):
                at_hint = value(hint) if lo <= hint <= hi else np.inf
                return (float(res.x), float(res.fun)) if res.fun <= at_hint else (float(hint), float(at_hint))
    grid = np.linspace(lo, hi, _ALPHA_GRID)
    values = data.value(log_l, log_s, grid, c, l)
    k = int(np.argmin(values))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, _ALPHA_GRID - 1)]
    res = minimize_scalar(value, bounds=(a, b), method="bounded", options={"xatol": 1e-7})
    if res.fun <= values[k]:
        return float(res.x), float(res.fun)
    return float(grid[k]), float(values[k])


def pac_bound(policy: GaussianPolicy | SamplingPlan, replay: Replay | BoundData, delta: float,
              kind: str = "cost", alpha: float | None = None, alpha_hint: float | None = None) -> BoundResult:
    """J+(nu, alpha) of eq. (5) on the replay: at the given alpha, or minimised over alpha (None),
    the search starting near alpha_hint when given (best_log_alpha).

    policy: nu (diagonal GaussianPolicy or SamplingPlan, or a full-covariance SamplingPlan).
    kind: "cost" (J = costs, b = batch.b) or "collision" (J = 1{collided}, b = 1).
    Returns BoundResult(value=None, reason=...) when the replay is empty or nu leaves the domain.
    """
    kind_ = replay.kind if isinstance(replay, BoundData) else kind
    plan, data, log_l, log_s, undefined = _prepare(policy, replay, delta, kind_)
    if undefined is not None:
        return undefined
    delta = float(delta)
    if alpha is None:
        hint = float(np.log(alpha_hint)) if alpha_hint is not None and alpha_hint > 0 else None
        la, value = best_log_alpha(data, log_l, log_s, delta, hint)
    else:
        alpha = float(alpha)
        if not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be finite and > 0, got {alpha}")
        la = float(np.log(alpha))
        value = float(data.value(log_l, log_s, la, np.log(1.0 / delta)))
    return _finish(value, float(np.exp(la)), delta, data.kind)


def cost_bound(policy, replay: Replay, delta: float, alpha: float | None = None) -> BoundResult:
    """The PAC bound on the expected cost J(nu) (eq. 5)."""
    return pac_bound(policy, replay, delta, "cost", alpha)


def collision_bound(policy, replay: Replay, delta: float, alpha: float | None = None) -> BoundResult:
    """The PAC bound on the collision probability: eq. 5 with J = 1{collision}, b = 1."""
    return pac_bound(policy, replay, delta, "collision", alpha)


def inrun_bound(policy: GaussianPolicy | SamplingPlan, replay: Replay, delta: float,
                joint: bool = True, alpha_hints: tuple[float | None, float | None] = (None, None)) -> tuple[BoundResult, BoundResult]:
    """(cost bound, collision bound) of nu on the replay, each minimised over its own alpha.

    joint=True (the default, what progress publishes): both claims hold together with probability
    >= 1 - delta, so each bound is computed at delta / 2 (union bound). joint=False: each at delta.
    alpha_hints: (cost, collision) alphas to start the searches from (the last iteration's).
    """
    delta = _check_delta(delta)
    d = delta / 2.0 if joint else delta
    return (pac_bound(policy, replay, d, "cost", alpha_hint=alpha_hints[0]),
            pac_bound(policy, replay, d, "collision", alpha_hint=alpha_hints[1]))


def bound_grad(policy: GaussianPolicy, replay: Replay, alpha: float, delta: float, kind: str = "cost"):
    """(J+, dJ+/dmu (n,), dJ+/dlog sigma (n,), dJ+/dlog alpha) at a diagonal nu inside the domain.

    The analytic gradient PROPS optimizes with (BoundData.value_and_grad). Raises DomainError
    outside the domain (a gradient of an undefined bound means nothing).
    """
    if not isinstance(policy, GaussianPolicy):
        policy = GaussianPolicy.from_plan(_as_plan(policy))
    data = window_data(replay, kind)
    _, reason = data.d2(policy.to_plan())
    if reason is not None:
        raise DomainError(reason)
    return data.value_and_grad(policy.mu, policy.sigma, float(np.log(alpha)), float(np.log(1.0 / _check_delta(delta))))
