"""The bound's compiled kernels (props/bound_kernel.py): the same bits whatever the number of threads
(the thread count is a resource setting, never a result setting), the former single loop to the bit
for one block, the numpy formulas within 1e-12 otherwise, and the window data shared, not restacked."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from props import bound_kernel
from props.algorithms import make_algorithm
from props.bound import (
    BoundData,
    _psi_log,
    clear_window_cache,
    exp_l,
    inrun_bound,
    pac_bound,
    set_threads,
    window_data,
)
from props.bound_kernel import BLOCK, log_l_diag, psi_sum_at, psi_sums, psi_sums_serial
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains


@pytest.fixture(autouse=True)
def _restore_threads():
    before = bound_kernel.threads()
    yield
    set_threads(before)


def _samples(U, n=4, seed=5):
    rng = np.random.default_rng(seed)
    xi = rng.normal(0.3, 1.2, (U, n))
    log_c = rng.normal(-1.0, 2.0, U)
    return xi, log_c, np.array([0.1, -0.2, 0.3, 0.0])[:n], np.array([0.8, 1.1, 0.9, 1.3])[:n]


def _bits(values) -> list[str]:
    """Every float of a nest of tuples, arrays and floats as its exact hex form."""
    out = []
    for v in values:
        if isinstance(v, (tuple, list)):
            out += _bits(v)
        else:
            out += [float(x).hex() for x in np.atleast_1d(np.asarray(v, dtype=np.float64))]
    return out


# -- the same bits for any thread count ---------------------------------------------------------------

@pytest.mark.parametrize("U", [BLOCK + 1, 3 * BLOCK + 17, 60000])
@pytest.mark.parametrize("log_alpha", [-5.0, 0.0, 320.0])
def test_kernels_give_the_same_bits_with_one_and_two_threads(U, log_alpha):
    xi, log_c, mu, sigma = _samples(U)
    results = []
    for threads in (1, 2, 1, 2):
        set_threads(threads)
        log_l = log_l_diag(xi, log_c, mu, sigma)
        results.append(_bits([psi_sums(xi, log_c, mu, sigma, log_alpha), log_l, exp_l(log_l),
                              psi_sum_at(log_l, exp_l(log_l), np.array([log_alpha, -1.0, 2.0]))]))
    assert all(r == results[0] for r in results[1:])


def _car_like_run(M, L, iterations, seed=0):
    """(alg, [(state, replay) per iteration]): PROPS on a cost that grows away from good car gains,
    collisions costing b = 20; each state drew its replay's newest batch."""
    alg = make_algorithm("props", {"M": M, "L": L})
    state = alg.init(np.array([0.5, 1.0, 1.0, 2.0]), np.array([0.3, 0.5, 1.0, 1.5]))
    replay = Replay(L)
    steps = []
    for it in range(iterations):
        xi = draw_gains(alg.plan(state), seed, it, range(M))
        rng = np.random.default_rng((seed, it))
        d2 = np.sum(((np.abs(xi) - [0.72, 0.75, 7.0, 8.1]) / [0.5, 0.5, 5.0, 5.0]) ** 2, axis=1)
        collided = rng.random(M) < 0.06 + 0.94 * (1.0 - np.exp(-0.5 * d2))
        costs = np.where(collided, 20.0, np.minimum(2.0 + 0.3 * d2 + rng.gamma(2.0, 0.5, M), 20.0))
        replay = replay.push(Batch(alg.plan(state), xi, costs, collided, 20.0))
        steps.append((state, replay))
        if it < iterations - 1:
            state, _ = alg.tell(state, replay)
    return alg, steps


def _car_like_window(M, L, seed=0):
    """(alg, state, replay): the window of L iterations and the state to update it from."""
    alg, steps = _car_like_run(M, L, L, seed)
    return (alg,) + steps[-1]


def test_a_props_update_and_its_certificate_are_bit_identical_with_one_and_two_threads():
    alg, state, replay = _car_like_window(M=5000, L=4)  # U = 20000 kept samples: 3 blocks
    assert BoundData(replay, "cost").xi.shape[0] > 2 * BLOCK
    runs = []
    for threads in (1, 2):
        set_threads(threads)
        clear_window_cache()
        new, info = alg.tell(state, replay)
        cost, collision = inrun_bound(alg.policy(new), replay, alg.config.delta)
        hinted = inrun_bound(alg.policy(new), replay, alg.config.delta, alpha_hints=(cost.alpha * 1.3, collision.alpha * 0.8))
        runs.append(_bits([new.mu, new.sigma, new.alpha, new.bound, info["props/bound_start"], cost.value, cost.alpha,
                           collision.value, collision.alpha, [r.value for r in hinted]]))
        evaluations = info["optimizer/evaluations"]
    assert runs[0] == runs[1] and evaluations > 3


def test_a_short_run_gives_the_same_bits_for_one_to_four_threads():
    """Everything a run computes from the bound (the window built by the updates themselves, each
    update, each certificate) at 1, 2, 3 and 4 threads, whatever the cores of the machine."""
    runs = {}
    for threads in (1, 2, 3, 4):
        set_threads(threads)
        clear_window_cache()
        alg, steps = _car_like_run(M=5000, L=4, iterations=4)  # windows of 2 to 3 blocks
        bits = []
        for state, replay in steps[1:]:
            new, _ = alg.tell(state, replay)
            bits += _bits([new.mu, new.sigma, new.alpha, new.bound] + [r.value for r in inrun_bound(alg.policy(new), replay, 0.05)])
        runs[threads] = bits
    assert runs[1] == runs[2] == runs[3] == runs[4] and len(runs[1]) == 3 * 12


def test_passes_from_another_thread_use_the_same_threads_and_give_the_same_bits():
    # A pipelined update runs beside the main thread; two passes may even run at once.
    xi, log_c, mu, sigma = _samples(4 * BLOCK)
    set_threads(1)
    want = _bits([psi_sums(xi, log_c, mu, sigma, 0.0)])
    set_threads(3)
    seen = []

    def beside():
        seen.append(_bits([psi_sums(xi, log_c, mu, sigma, 0.0)]))

    others = [threading.Thread(target=beside) for _ in range(2)]
    for t in others:
        t.start()
    beside()
    for t in others:
        t.join()
    assert seen == [want] * 3
    assert any(t.name.startswith("props-bound") for t in threading.enumerate())


# -- against the former kernel and the numpy formulas --------------------------------------------------

@pytest.mark.parametrize("U", [1, 7, 6000, BLOCK])
def test_one_block_is_the_former_single_loop_to_the_bit(U):
    xi, log_c, mu, sigma = _samples(U)
    for threads in (1, 2):
        set_threads(threads)
        for log_alpha in (-5.0, 0.0, 320.0):
            assert _bits([psi_sums(xi, log_c, mu, sigma, log_alpha)]) == _bits([psi_sums_serial(xi, log_c, mu, sigma, log_alpha)])


@pytest.mark.parametrize("U", [BLOCK + 1, 60000, 250000])
def test_several_blocks_match_the_single_loop_within_1e_12(U):
    # Only the order of the additions differs (blocks, then the blocks' partials): each sum of U
    # positive terms carries at most ~U eps of relative rounding in either order; the gradient's
    # signed sums are compared against the scale of their terms (sum of |x psi' z|).
    xi, log_c, mu, sigma = _samples(U)
    new = psi_sums(xi, log_c, mu, sigma, -1.0)
    old = psi_sums_serial(xi, log_c, mu, sigma, -1.0)
    assert new[0] == pytest.approx(old[0], rel=1e-12) and new[1] == pytest.approx(old[1], rel=1e-12)
    scale = psi_sums_serial(np.abs(xi - mu) + mu, log_c, mu, sigma, -1.0)[2]  # the same weights times |z|
    assert np.all(np.abs(new[2] - old[2]) <= 1e-12 * scale), (new[2] - old[2], scale)
    np.testing.assert_allclose(new[3], old[3], rtol=1e-12)


def test_log_l_and_psi_sums_match_numpy_across_the_float64_range():
    """log l from the kernel against the density formula; sum psi(alpha l) against props.bound's
    numpy psi, where alpha l overflows float64 (log x > 300), where l itself overflows or
    underflows (log l > 709, < -745) and where log l = -inf."""
    U = 3 * BLOCK + 5
    xi, log_c, mu, sigma = _samples(U)
    plan = SamplingPlan(mu, sigma)
    want = log_c + plan.log_pdf(xi) + 0.5 * 4 * math.log(2 * math.pi)
    got = log_l_diag(xi, log_c, mu, sigma)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    rng = np.random.default_rng(1)
    log_l = np.concatenate([rng.normal(-2.0, 3.0, U), [800.0, 710.0, -746.0, -800.0, -np.inf, 299.0, 301.0]])
    l = exp_l(log_l)
    for log_alpha in (-40.0, -3.0, 0.0, 5.0, 60.0, 320.0, 700.0):
        for threads in (1, 2):
            set_threads(threads)
            got = psi_sum_at(log_l, l, np.array([log_alpha]))[0]
            assert got == pytest.approx(_psi_log(log_alpha + log_l).sum(), rel=1e-12), log_alpha
    # Several alphas in one pass are the same numbers as one at a time.
    grid = np.linspace(-3.0, 3.0, 24)
    assert _bits([psi_sum_at(log_l, l, grid)]) == _bits([psi_sum_at(log_l, l, grid[g:g + 1]) for g in range(24)])


def test_exp_l_is_numpys_exp_across_the_float64_range_with_one_and_two_threads():
    # The blocked exp (threads share it like the other passes) must give what np.exp gave: the same
    # l, so the same bounds. Within an ulp (numpy may use its own AVX-512 loop where libm is used here).
    rng = np.random.default_rng(3)
    a = np.r_[rng.uniform(-800.0, 800.0, 3 * BLOCK), rng.normal(0.0, 3.0, BLOCK), -np.inf, np.inf, 0.0, -745.2, 709.8]
    with np.errstate(over="ignore", under="ignore"):
        ref = np.exp(a)
    outs = []
    for threads in (1, 2):
        set_threads(threads)
        outs.append(exp_l(a))
    assert np.array_equal(outs[0], outs[1])
    np.testing.assert_allclose(outs[0], ref, rtol=3e-16, atol=0.0)
    assert np.array_equal(np.isinf(outs[0]), np.isinf(ref)) and np.array_equal(outs[0] == 0.0, ref == 0.0)


def test_the_bound_at_fixed_alpha_matches_the_numpy_formula():
    alg, state, replay = _car_like_window(M=3000, L=3)
    data = BoundData(replay, "collision")
    plan = alg.policy(state)
    log_l = data.log_c + plan.log_pdf(data.xi) + 0.5 * data.n * math.log(2 * math.pi)
    got = pac_bound(plan, replay, 0.05, kind="collision", alpha=0.01)
    d2, _ = data.d2(plan)
    log_s = float(np.logaddexp.reduce(data.log_mb2 + d2))
    la = math.log(0.01)
    want = (_psi_log(la + log_l).sum() + math.log(20)) / (0.01 * data.N) + math.exp(la + log_s - math.log(2 * data.N))
    assert got.value == pytest.approx(want, rel=1e-12)


# -- settings and shared data ----------------------------------------------------------------------------

def test_set_threads_defaults_to_the_cores_numba_sees_and_refuses_what_is_not_a_count():
    assert set_threads(None) == bound_kernel.default_threads() == bound_kernel.threads() >= 1
    assert set_threads(1) == 1 == bound_kernel.threads()
    assert set_threads(np.int64(3)) == 3  # more than the cores is allowed (it only oversubscribes them)
    for bad in (0, -1, 1025, 1.5, True, "2"):
        with pytest.raises(ValueError, match=r"\[1, 1024\]"):
            set_threads(bad)
    assert bound_kernel.threads() == 3


def test_the_window_data_is_shared_while_the_batches_are_the_same_objects():
    _, _, replay = _car_like_window(M=200, L=3)
    clear_window_cache()
    data = window_data(replay, "cost")
    assert window_data(Replay(5, replay.batches), "cost") is data  # another replay, the same batches
    assert window_data(replay, "collision") is not data
    assert not data.xi.flags.writeable and not data.log_c.flags.writeable
    # An audited batch is a new object: new data, even with equal contents.
    old = replay.batches[0]
    again = Batch(old.plan, old.xi, old.costs, old.collided, old.b)
    fresh = window_data(Replay(3, (again,) + replay.batches[1:]), "cost")
    assert fresh is not data and np.array_equal(fresh.xi, data.xi)
