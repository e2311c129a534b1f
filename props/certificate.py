"""The held-out certificate: upper confidence bounds on expected cost and on P(collision) from K
i.i.d. samples drawn after the policy (or gain vector) was fixed.

The in-run bound (props.bound, eq. 5 on the replay window that chose the policy) is empirical: the
policy was selected on that data, so its 1 - delta does not hold for it. Here the K samples are new
draws of a fixed target, so they are i.i.d. with costs in [0, b] and collision flags in {0, 1}, and
a bound for bounded i.i.d. means holds by construction (docs/algorithms.md, "The held-out
certificate", has the comparison behind the default).

    collision_upper(k, n, delta)                  exact one-sided Clopper-Pearson upper bound
    cost_upper(costs, b, delta, method=...)       one-sided upper bound on E[cost], by name:
        "betting"    Waudby-Smith & Ramdas (2024): one-sided capital process, predictable plug-in
                     bets tuned to the fixed n, inverted over the candidate mean (the default:
                     the tightest of the four in every case measured)
        "bernstein"  Maurer & Pontil (2009), Theorem 4 (empirical Bernstein, one-sided)
        "hoeffding"  Hoeffding (1963): the reference everyone knows
        "pac"        the seed paper's eq. 5 with every importance weight 1, alpha optimised
                     (props.bound.pac_bound on a one-batch replay drawn from the plan it bounds)
    certify_held_out(costs, collided, b, delta)   a Certificate: both claims jointly (delta/2 each)

Every bound is one-sided at confidence 1 - delta, float64, clipped to the trivial bound (b for a
cost, 1 for a probability): a value there is vacuous and the text says so.

The betting bound depends on the order of the samples (its bets are predictable): pass them in the
order they were drawn (sample index), never sorted or grouped by value, which would break the
i.i.d. sequence its martingale argument needs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.stats import beta as beta_dist

# Not props.certificate/N, the run's self-describing certificate file (protocol/records.py): this is the
# library's bounds of one sample set, a smaller shape that verify would mistake for an old file.
SCHEMA = "props.certificate-bounds/1"
METHODS = ("betting", "bernstein", "hoeffding", "pac")
DEFAULT_METHOD = "betting"
COLLISION_METHOD = "clopper-pearson"
# The betting bound's truncation c of the bets (lambda <= c / (1 - m)): Waudby-Smith & Ramdas
# suggest 1/2 or 3/4; in bench/bench_certificate_bounds.py they agree within 0.2% at K >= 1000.
BET_TRUNCATION = 0.5
_XTOL = 1e-12  # on the [0, 1] scale; the betting root is returned this much above brentq's


def _check_delta(delta) -> float:
    if isinstance(delta, bool) or not isinstance(delta, (int, float, np.floating, np.integer)):
        raise TypeError(f"delta must be a number in (0, 1), got {delta!r}")
    delta = float(delta)
    if not (0.0 < delta < 1.0):
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    return delta


def _check_b(b) -> float:
    if isinstance(b, bool) or not isinstance(b, (int, float, np.floating, np.integer)):
        raise TypeError(f"b must be a finite number > 0, got {b!r}")
    b = float(b)
    if not (math.isfinite(b) and b > 0):
        raise ValueError(f"b must be finite and > 0, got {b}")
    return b


def _check_costs(costs, b: float) -> np.ndarray:
    """costs: (K,) finite, in [0, b], K >= 2 (the empirical Bernstein bound needs a variance)."""
    x = np.asarray(costs, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < 2:
        raise ValueError(f"costs must have shape (K,) with K >= 2, got {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.isfinite(x))
        raise ValueError(f"costs must be finite, got non-finite entries at {bad[:10].tolist()} of {x.shape}")
    outside = (x < 0) | (x > b)
    if np.any(outside):
        bad = np.flatnonzero(outside)
        raise ValueError(f"costs must lie in [0, b] = [0, {b}], got {x[bad[:5]].tolist()} at {bad[:5].tolist()} "
                         f"({bad.size} of {x.shape[0]}); saturate costs at the declared b")
    return x


# -- collisions --------------------------------------------------------------------------------

def collision_upper(k: int, n: int, delta: float) -> float:
    """Exact one-sided Clopper-Pearson upper bound on P(collision) from k collisions in n i.i.d. trials.

    The largest p with P(Binomial(n, p) <= k) >= delta, i.e. the (1 - delta) quantile of
    Beta(k + 1, n - k); 1 when k = n, and 1 - delta^(1/n) when k = 0.
    """
    for name, value in (("k", k), ("n", n)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an integer, got {value!r}")
    k, n = int(k), int(n)
    if n < 1 or not (0 <= k <= n):
        raise ValueError(f"need n >= 1 and 0 <= k <= n, got k = {k}, n = {n}")
    delta = _check_delta(delta)
    if k == n:
        return 1.0
    return float(beta_dist.ppf(1.0 - delta, k + 1, n - k))


# -- cost bounds, each on x = costs / b in [0, 1] ----------------------------------------------

def hoeffding_upper(costs, b: float, delta: float) -> float:
    """Hoeffding: E[J] <= mean + b sqrt(log(1/delta) / (2 K))."""
    b, delta = _check_b(b), _check_delta(delta)
    x = _check_costs(costs, b) / b
    return b * min(1.0, float(x.mean()) + math.sqrt(math.log(1.0 / delta) / (2.0 * x.shape[0])))


def bernstein_upper(costs, b: float, delta: float) -> float:
    """Maurer & Pontil (2009), Theorem 4, on x = J / b in [0, 1]: with probability >= 1 - delta,
    E x <= mean + sqrt(2 V log(2/delta) / K) + 7 log(2/delta) / (3 (K - 1)), V the unbiased sample
    variance (their V_n = 1/(K(K-1)) sum_{i<j} (x_i - x_j)^2). One-sided as stated; the 2 in
    log(2/delta) pays for bounding the variance from the same sample."""
    b, delta = _check_b(b), _check_delta(delta)
    x = _check_costs(costs, b) / b
    n = x.shape[0]
    log2d = math.log(2.0 / delta)
    v = float(np.var(x, ddof=1))
    return b * min(1.0, float(x.mean()) + math.sqrt(2.0 * v * log2d / n) + 7.0 * log2d / (3.0 * (n - 1)))


def pac_upper(costs, b: float, delta: float) -> float:
    """The seed paper's eq. 5 with all importance weights 1, alpha optimised.

    Computed by props.bound.pac_bound itself on a replay of ONE batch drawn from the very plan it
    bounds (nu = nu_1, so every weight pi_nu / pi_1 is 1 and D2 = 0):
        J+(a) = 1/(aK) sum_j psi(a J_j) + a b^2 / 2 + log(1/delta) / (aK),  minimised over a > 0.
    The plan is a placeholder (the costs carry all the information); its gains are all 0."""
    from .bound import pac_bound
    from .replay import Batch, Replay
    from .sampling import SamplingPlan

    b, delta = _check_b(b), _check_delta(delta)
    x = _check_costs(costs, b)
    n = x.shape[0]
    plan = SamplingPlan(np.zeros(1), np.ones(1))
    batch = Batch(plan, np.zeros((n, 1)), x, np.zeros(n, dtype=bool), b)
    result = pac_bound(plan, Replay(1, (batch,)), delta, "cost")
    return b if result.value is None else min(b, result.value)


def _running_estimates(x: np.ndarray, verified: np.ndarray | None) -> np.ndarray:
    """sigma2_{t-1}, t = 1..n: Waudby-Smith & Ramdas's regularised running variance before sample t,
    mu_t = (1/2 + sum_{i<=t} x_i) / (t + 1), sigma2_t = (1/4 + sum_{i<=t} (x_i - mu_i)^2) / (t + 1),
    sigma2_0 = 1/4. With `verified` (n,) bool, the sums and the count t run over verified samples
    only (the bets then depend on no value a liar could have written: see betting_upper)."""
    n = x.shape[0]
    if verified is None:
        t = np.arange(1, n + 1, dtype=np.float64)
        mu = (0.5 + np.cumsum(x)) / (t + 1.0)
        sigma2 = (0.25 + np.cumsum((x - mu) ** 2)) / (t + 1.0)
    else:
        v = np.asarray(verified, dtype=bool)
        t = np.cumsum(v).astype(np.float64)
        mu = (0.5 + np.cumsum(np.where(v, x, 0.0))) / (t + 1.0)
        sigma2 = (0.25 + np.cumsum(np.where(v, (x - mu) ** 2, 0.0))) / (t + 1.0)
    return np.concatenate(([0.25], sigma2[:-1]))


def _predictable_bets(x: np.ndarray, delta: float, verified: np.ndarray | None = None) -> np.ndarray:
    """lambda_t = sqrt(2 log(1/delta) / (n sigma2_{t-1})), t = 1..n: the predictable plug-in bet for a
    fixed n (Waudby-Smith & Ramdas's choice for a confidence interval at a fixed sample size), with
    their regularised running estimates (_running_estimates)."""
    n = x.shape[0]
    return np.sqrt(2.0 * math.log(1.0 / delta) / (n * _running_estimates(x, verified)))


def _log_wealth(m: float, x: np.ndarray, lam: np.ndarray, c: float, candidates: np.ndarray | None = None,
                lies: int = 0) -> float:
    """max_{t <= n} log K_t(m), K_t(m) = prod_{i<=t} (1 + lambda_i(m) (m - x_i)): the capital of a
    bettor who wins when the mean is below m. lambda_i(m) = min(lambda_i, c / (1 - m)) keeps every
    factor >= 1 - c > 0. Each factor is nondecreasing in m (also where the truncation binds:
    d/dm [(m - x)/(1 - m)] = (1 - x)/(1 - m)^2 >= 0), so this is nondecreasing in m.

    lies > 0: a lower bound on the same capital of every sequence that differs from x in at most
    `lies` of the positions `candidates` (indices), each anywhere in [0, 1]. Such a change divides
    factor i by at most (1 + lambda_i(m)(m - x_i)) / (1 + lambda_i(m)(m - 1)) (the factor is
    decreasing in x_i and the bets do not depend on x_i), so every K_t(m) loses at most the sum of
    the `lies` largest of those log ratios over the candidates."""
    lam_m = lam if m >= 1.0 else np.minimum(lam, c / (1.0 - m))
    f = np.log1p(lam_m * (m - x))
    log_k = np.cumsum(f)
    best = float(log_k.max())
    if lies > 0 and candidates is not None and candidates.size:
        drop = f[candidates] - np.log1p(lam_m[candidates] * (m - 1.0))
        k = min(int(lies), drop.size)
        best -= float(np.partition(drop, drop.size - k)[drop.size - k:].sum())
    return max(0.0, best)


def _invert(f, lo: float, hi0: float) -> float:
    """The smallest m in [lo, 1] found with f(m) >= 0 by a bracketed root search, f nondecreasing
    (or, for the lie-robust capital, only checked at the point returned): 1 when none is found."""
    if f(lo) >= 0.0:
        return lo
    hi = min(1.0, hi0)
    if f(hi) < 0.0:
        lo, hi = hi, 1.0
        if f(hi) < 0.0:
            return 1.0
    root = min(1.0, brentq(f, lo, hi, xtol=_XTOL) + _XTOL)
    # The robust capital need not be monotone where the truncation binds: the bound is valid at any
    # point where the criterion holds (the true capital is monotone), so move up until it does.
    while f(root) < 0.0 and root < hi:
        root = min(hi, root + max(_XTOL, (hi - root) / 2.0))
    return root


def _candidates(n: int, lies: int, unverified) -> np.ndarray | None:
    if not lies:
        return None
    if unverified is None:
        return np.arange(n)
    u = np.asarray(unverified, dtype=bool)
    if u.shape != (n,):
        raise ValueError(f"unverified must have shape ({n},), got {u.shape}")
    return np.flatnonzero(u)


def _check_lies(lies) -> int:
    if isinstance(lies, bool) or not isinstance(lies, (int, np.integer)) or lies < 0:
        raise ValueError(f"lies must be an integer >= 0, got {lies!r}")
    return int(lies)


def _check_variance(variance) -> float:
    v = float(variance)
    if not (math.isfinite(v) and 0.0 < v <= 0.25):
        raise ValueError(f"variance (of x = J / b in [0, 1]) must be in (0, 1/4], got {variance!r}")
    return v


def prior_variance(x) -> float:
    """A variance for bets fixed before the samples they bet on, from earlier samples x in [0, 1]
    (e.g. a run's last training batch): Waudby-Smith & Ramdas's regularised estimate,
    (1/4 + sum (x - mean)^2) / (n + 1), at most 1/4; 1/4 without samples."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if x.size == 0:
        return 0.25
    return float(min(0.25, (0.25 + np.sum((x - x.mean()) ** 2)) / (x.size + 1.0)))


def betting_upper(costs, b: float, delta: float, c: float = BET_TRUNCATION, *, verified=None, unverified=None,
                  lies: int = 0, variance: float | None = None) -> float:
    """One-sided betting upper bound (Waudby-Smith & Ramdas 2024) on E[J] for J in [0, b].

    On x = J / b: U = inf{m >= mean : max_{t<=n} K_t(m) >= 1/delta} (1 if no m < 1 qualifies), K_t
    the one-sided capital process of `_log_wealth` with the fixed-n predictable bets of
    `_predictable_bets`. Validity: at the true mean mu every factor has conditional mean 1 (the bet
    is fixed before x_t is seen), so K_t(mu) is a nonnegative martingale from 1 and Ville's
    inequality gives P(max_t K_t(mu) >= 1/delta) <= delta; as K is nondecreasing in m, mu <= U
    outside that event. (This is the hedged-capital construction with all the weight on the one
    capital that bets against large means; the running maximum, the paper's running intersection,
    is free under Ville.) Starting the search at the empirical mean can only raise U, so U >= mean
    always. The root is found by brentq on the monotone log capital: about 10 passes over the data.

    Costs that may hold lies (docs/algorithms.md, "Lies that escaped the audit"): verified (n,) bool
    marks the samples whose cost the coordinator computed itself on an independent coin (the bets
    are then computed from those alone, so they are predictable whatever a liar wrote); lies is a
    bound on how many of the positions marked `unverified` (n,) bool (default: all) differ from the
    truth. The bound then holds for the true costs: it is the smallest m at which the capital of
    every sequence within `lies` changes of those positions reaches 1/delta (_log_wealth).

    variance: bets fixed before any sample, lambda = sqrt(2 log(1/delta) / (n variance)) for every
    t (variance of x = J / b, e.g. prior_variance of earlier samples): they depend on no value of
    these samples, so no liar can steer them, and the bound depends on nothing but the samples and
    the lies allowed (not on which samples an audit's coins picked).
    """
    b, delta = _check_b(b), _check_delta(delta)
    if not (0.0 < c < 1.0):
        raise ValueError(f"c (the bet truncation) must be in (0, 1), got {c}")
    lies = _check_lies(lies)
    costs = _check_costs(costs, b)
    x = costs / b
    n = x.shape[0]
    if verified is not None and np.asarray(verified).shape != (n,):
        raise ValueError(f"verified must have shape ({n},), got {np.asarray(verified).shape}")
    cand = _candidates(n, lies, unverified)
    if variance is None:
        lam = _predictable_bets(x, delta, verified)
    else:
        lam = np.full(n, math.sqrt(2.0 * math.log(1.0 / delta) / (n * _check_variance(variance))))
    target = math.log(1.0 / delta)
    f = lambda m: _log_wealth(m, x, lam, c, cand, lies) - target  # noqa: E731
    floor = float(costs.mean())  # b * mean(x) may differ from it in the last bit
    lo = min(1.0, float(x.mean()))
    # Hoeffding's bound (moved by the lies) is nearly always above the root: a short bracket.
    hi = lo + math.sqrt(target / (2.0 * n)) + lies / n
    u = _invert(f, lo, hi)
    if u >= 1.0:
        return b
    return min(b, max(floor, b * u))


def hoeffding_upper_with_lies(costs, b: float, delta: float, *, unverified=None, lies: int = 0) -> float:
    """Hoeffding on the worst sequence within `lies` changes of the `unverified` positions: the
    `lies` lowest of them raised to b (the bound is increasing in every cost)."""
    b, delta = _check_b(b), _check_delta(delta)
    lies = _check_lies(lies)
    x = _check_costs(costs, b).copy()
    cand = _candidates(x.shape[0], lies, unverified)
    if cand is not None and cand.size:
        k = min(lies, cand.size)
        x[cand[np.argsort(x[cand], kind="stable")[:k]]] = b
    return hoeffding_upper(x, b, delta)


def lies_upper(detected: int, p: float, delta: float) -> int:
    """Upper confidence bound on the lies an audit missed, from the `detected` lies its coins found.

    Every submitted sample is audited (re-simulated by the coordinator) on its own coin of
    probability p, drawn from the OS's entropy after the sample's value is fixed; so, in the order
    the coins are drawn, whether each successive lie is caught is an i.i.d. Bernoulli(p) sequence,
    whatever an adaptive attacker does (it decides to lie before the coin exists). With D lies caught
    so far, the lies missed are at most G_{D+1}, the failures before the (D+1)-th success of that
    sequence, a negative binomial NB(D + 1, p). So P(exists a time with missed > f(D)) <=
    sum_d P(G_{d+1} > f(d)) <= delta when f(d) is the NB(d + 1, p) quantile at 1 - delta w_d,
    w_d = 6 / (pi^2 (d + 1)^2): valid at every time at once (a sequential certification stops
    whenever it likes). Returns f(detected); 0 when p = 1 (every sample is checked)."""
    from scipy.stats import nbinom

    delta = _check_delta(delta)
    if isinstance(detected, bool) or not isinstance(detected, (int, np.integer)) or detected < 0:
        raise ValueError(f"detected must be an integer >= 0, got {detected!r}")
    if not (0.0 < p <= 1.0):
        raise ValueError(f"p (the audit probability) must be in (0, 1], got {p}")
    if p >= 1.0:
        return 0
    d = int(detected)
    level = delta * 6.0 / (math.pi**2 * (d + 1) ** 2)
    u = int(nbinom.ppf(1.0 - level, d + 1, p))
    while nbinom.sf(u, d + 1, p) > level:  # ppf's rounding: P(G > u) <= level must hold
        u += 1
    while u > 0 and nbinom.sf(u - 1, d + 1, p) <= level:
        u -= 1
    return u


_COST_BOUNDS = {"betting": betting_upper, "bernstein": bernstein_upper, "hoeffding": hoeffding_upper, "pac": pac_upper}


def cost_upper(costs, b: float, delta: float, method: str = DEFAULT_METHOD) -> float:
    """One-sided (1 - delta) upper confidence bound on E[J] from K i.i.d. costs (K,) in [0, b], by
    method name (METHODS; the default is DEFAULT_METHOD). At most b; b means vacuous."""
    if method not in _COST_BOUNDS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return _COST_BOUNDS[method](costs, b, delta)


# -- the certificate ---------------------------------------------------------------------------

def _percent(p: float) -> str:
    return f"{100.0 * p:.3g}%"


@dataclass(frozen=True)
class Certificate:
    """A held-out certificate of one fixed target (a policy, or a gain vector).

    K: held-out samples. delta: the claim holds with probability >= 1 - delta. joint: cost and
    collision claimed together, each bound at delta / 2 (union bound); else each at delta on its
    own. b: the declared cost bound. cost_mean, cost_bound: empirical mean and upper bound of the
    expected cost (cost_method, one of METHODS). collisions, collision_rate, collision_bound:
    count, rate and Clopper-Pearson upper bound of P(collision).
    """

    K: int
    delta: float
    joint: bool
    b: float
    cost_mean: float
    cost_bound: float
    cost_method: str
    collisions: int
    collision_rate: float
    collision_bound: float

    def __post_init__(self) -> None:
        if isinstance(self.K, bool) or not isinstance(self.K, (int, np.integer)) or self.K < 2:
            raise ValueError(f"Certificate.K must be an integer >= 2, got {self.K!r}")
        if isinstance(self.collisions, bool) or not isinstance(self.collisions, (int, np.integer)) or not 0 <= self.collisions <= self.K:
            raise ValueError(f"Certificate.collisions must be an integer in [0, K = {self.K}], got {self.collisions!r}")
        if not isinstance(self.joint, (bool, np.bool_)):
            raise ValueError(f"Certificate.joint must be a bool, got {self.joint!r}")
        if self.cost_method not in METHODS:
            raise ValueError(f"Certificate.cost_method must be one of {METHODS}, got {self.cost_method!r}")
        object.__setattr__(self, "K", int(self.K))
        object.__setattr__(self, "collisions", int(self.collisions))
        object.__setattr__(self, "joint", bool(self.joint))
        object.__setattr__(self, "delta", _check_delta(self.delta))
        object.__setattr__(self, "b", _check_b(self.b))
        for name in ("cost_mean", "cost_bound", "collision_rate", "collision_bound"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ValueError(f"Certificate.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not 0.0 <= self.cost_mean <= self.cost_bound <= self.b:
            raise ValueError(f"Certificate: need 0 <= cost_mean <= cost_bound <= b, got {self.cost_mean}, {self.cost_bound}, {self.b}")
        if not 0.0 <= self.collision_rate <= self.collision_bound <= 1.0:
            raise ValueError(f"Certificate: need 0 <= collision_rate <= collision_bound <= 1, got {self.collision_rate}, {self.collision_bound}")

    @property
    def delta_each(self) -> float:
        """The confidence parameter each bound was computed at."""
        return self.delta / 2.0 if self.joint else self.delta

    @property
    def cost_vacuous(self) -> bool:
        return self.cost_bound >= self.b

    @property
    def collision_vacuous(self) -> bool:
        return self.collision_bound >= 1.0

    @property
    def text(self) -> str:
        """One line for a person, e.g. "held-out, 3000 rollouts: with probability >= 95% the
        controller collides in <= 7.9% of random contexts and its expected cost is <= 3.1"."""
        confidence = f"{100.0 * (1.0 - self.delta):.10g}%"
        coll = ("its collision bound is vacuous (>= 100%)" if self.collision_vacuous
                else f"the controller collides in <= {_percent(self.collision_bound)} of random contexts")
        cost = (f"its expected-cost bound is vacuous (>= b = {self.b:.4g})" if self.cost_vacuous
                else f"its expected cost is <= {self.cost_bound:.3g}")
        claim = f"with probability >= {confidence}" if self.joint else f"each with probability >= {confidence}"
        return f"held-out, {self.K} rollouts: {claim} {coll} and {cost}"

    def to_dict(self) -> dict:
        """JSON-able, schema props.certificate-bounds/1 (all floats finite)."""
        return {
            "schema": SCHEMA,
            "held_out": True,
            "K": self.K,
            "delta": self.delta,
            "joint": self.joint,
            "delta_each": self.delta_each,
            "b": self.b,
            "cost_mean": self.cost_mean,
            "cost_bound": self.cost_bound,
            "cost_method": self.cost_method,
            "cost_vacuous": self.cost_vacuous,
            "collisions": self.collisions,
            "collision_rate": self.collision_rate,
            "collision_bound": self.collision_bound,
            "collision_method": COLLISION_METHOD,
            "collision_vacuous": self.collision_vacuous,
            "text": self.text,
        }

    @classmethod
    def from_dict(cls, values: dict) -> "Certificate":
        """The inverse of to_dict; the derived fields (delta_each, *_vacuous, text) must agree."""
        if not isinstance(values, dict) or values.get("schema") != SCHEMA:
            raise ValueError(f"not a {SCHEMA} certificate: schema = {values.get('schema') if isinstance(values, dict) else values!r}")
        names = ("K", "delta", "joint", "b", "cost_mean", "cost_bound", "cost_method", "collisions", "collision_rate", "collision_bound")
        missing = [n for n in names if n not in values]
        if missing:
            raise ValueError(f"certificate: missing field(s) {missing}")
        cert = cls(**{n: values[n] for n in names})
        derived = cert.to_dict()
        for name in ("delta_each", "cost_vacuous", "collision_vacuous", "text", "collision_method", "held_out"):
            if name in values and values[name] != derived[name]:
                raise ValueError(f"certificate: {name} = {values[name]!r} does not follow from the fields ({derived[name]!r})")
        return cert


def certify_held_out(costs, collided, b: float, delta: float = 0.05, method: str = DEFAULT_METHOD,
                     joint: bool = True) -> Certificate:
    """The certificate of a fixed target from its K held-out samples.

    costs: (K,) in [0, b], in sample order. collided: (K,) bool (or 0/1). joint=True: the cost and
    the collision claims hold together with probability >= 1 - delta, each bound at delta / 2.
    """
    b, delta = _check_b(b), _check_delta(delta)
    x = _check_costs(costs, b)
    hit = np.asarray(collided)
    if hit.shape != x.shape:
        raise ValueError(f"collided must have shape {x.shape} like costs, got {hit.shape}")
    if hit.dtype != np.bool_:
        if not (np.issubdtype(hit.dtype, np.integer) and np.all((hit == 0) | (hit == 1))):
            raise ValueError(f"collided must be bool (or 0/1), got dtype {hit.dtype}")
        hit = hit.astype(bool)
    d = delta / 2.0 if joint else delta
    K, k = int(x.shape[0]), int(np.count_nonzero(hit))
    mean = min(b, float(x.mean()))
    # Every bound is >= the mean it was computed from; max() only absorbs a last-bit rounding
    # difference between mean(costs) and b * mean(costs / b).
    return Certificate(K=K, delta=delta, joint=joint, b=b, cost_mean=mean,
                       cost_bound=max(mean, cost_upper(x, b, d, method)), cost_method=method, collisions=k,
                       collision_rate=k / K, collision_bound=collision_upper(k, K, d))
