"""The batch's bookkeeping: every index filled exactly once, leases reissued, backups at the tail."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.leases import LeaseBook, LeasePolicy

POLICY = LeasePolicy(target_s=0.25, first_size=4, max_size=64, min_deadline_s=1.0, deadline_factor=4.0)


def results(rec, value=1.0, n=2):
    k = rec.stop - rec.start
    return np.full((k, n), value), np.full(k, value), np.zeros(k, bool)


def test_leases_partition_the_batch_then_backups_duplicate_the_oldest():
    book = LeaseBook(M=12, n=2, policy=POLICY)  # 2 workers: at most ceil(12 / 4) = 3 per lease
    a = book.grant("w1", 0.0, 2, now=0.0)
    b = book.grant("w2", 0.0, 2, now=0.0)
    c = book.grant("w1", 0.0, 2, now=0.0)
    assert book.grant("w1", 0.0, 2, now=0.0) is None  # at most MAX_OPEN = 2 open leases a worker
    d = book.grant("w3", 0.0, 2, now=0.0)
    assert [(r.start, r.stop) for r in (a, b, c, d)] == [(0, 3), (3, 6), (6, 9), (9, 12)]
    # Nothing free: w2 gets a backup of the oldest lease not its own.
    backup = book.grant("w2", 0.0, 2, now=0.1)
    assert backup.backup_of == a.lease and (backup.start, backup.stop) == (0, 3)
    # Only one backup per lease: w3 now backs up c, the oldest with no backup that is not its own.
    other = book.grant("w3", 0.0, 2, now=0.1)
    assert other.backup_of in (b.lease, c.lease)


def test_first_valid_result_wins_and_duplicates_are_counted():
    book = LeaseBook(M=8, n=2, policy=POLICY)
    a = book.grant("w1", 0.0, 1, now=0.0)
    rest = book.grant("w1", 0.0, 1, now=0.0)
    backup = book.grant("w2", 0.0, 1, now=0.0)
    assert backup.backup_of == a.lease
    assert book.accept(backup, backup.start, *results(backup, 2.0)) == (4, 0)
    assert book.accept(a, a.start, *results(a, 1.0)) == (0, 4)
    book.accept(rest, rest.start, *results(rest, 5.0))
    assert book.complete and np.all(book.costs[:4] == 2.0) and np.all(book.costs[4:] == 5.0)
    assert book.counts["duplicates"] == 4


def test_expired_lease_is_reissued_and_late_result_is_a_duplicate():
    book = LeaseBook(M=4, n=2, policy=LeasePolicy(first_size=4, min_deadline_s=1.0, max_size=4))
    a = book.grant("w1", 0.0, 1, now=0.0)
    assert (a.start, a.stop) == (0, 2)
    b = book.grant("w1", 0.0, 1, now=0.0)
    assert book.grant("w1", 0.0, 1, now=0.5) is None  # its own leases only: no self-backup
    assert book.fully_leased
    assert [r.lease for r in book.expire(now=a.deadline + 0.01)] == [a.lease, b.lease]
    assert not book.fully_leased  # expired: its indices are free again
    again = book.grant("w2", 0.0, 1, now=2.0)
    assert (again.start, again.stop) == (0, 2)
    book.accept(again, 0, *results(again, 3.0))
    assert book.accept(a, 0, *results(a, 9.0)) == (0, 2)  # the healed worker's late result
    assert np.all(book.costs[:2] == 3.0)


def test_dropped_worker_frees_its_indices_at_once():
    book = LeaseBook(M=8, n=2, policy=POLICY)
    a = book.grant("w1", 0.0, 2, now=0.0)
    assert book.drop_worker("w1") == [a]
    again = book.grant("w2", 0.0, 2, now=0.0)
    assert again.start == a.start


def test_lease_size_follows_the_worker_rate_and_leaves_a_share_for_others():
    book = LeaseBook(M=300, n=2, policy=POLICY)
    assert book.grant("w", 40.0, 1, 0.0).stop - 0 == 10  # 40 samples/s * 0.25 s
    assert book.grant("w", 1e6, 1, 0.0).stop - 10 == 64  # capped by max_size
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    assert book.grant("w", 1e6, 3, 0.0).stop == 50  # an even share of 300 over 2 * 3 workers


def test_lease_shares_follow_measured_speed_with_a_floor_against_liars():
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    # Two equal workers: one lease each covers the batch.
    a = book.grant("a", 1e4, 2, 0.0, pool_rate=2e4)
    b = book.grant("b", 1e4, 2, 0.0, pool_rate=2e4)
    assert (a.start, a.stop, b.start, b.stop) == (0, 150, 150, 300)
    # Rates that jitter around equal give equal shares (a 140 / 160 split would move every range).
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    assert book.grant("a", 1.4e4, 2, 0.0, pool_rate=3e4).stop == 150
    # A worker twice as fast as the other takes two thirds.
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    assert book.grant("fast", 2e4, 2, 0.0, pool_rate=3e4).stop == 200
    # A claimed huge rate takes at most the batch, and an honest worker still gets half an even share.
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    assert book.grant("honest", 1e4, 2, 0.0, pool_rate=1e300).stop == 75
    assert book.grant("liar", 1e300, 2, 0.0, pool_rate=1e300).stop == 300
    # The worker's own rate still caps the lease at about target_s of its work.
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    assert book.grant("slow", 40.0, 1, 0.0, pool_rate=40.0).stop == 10


def test_affinity_offers_each_worker_its_previous_range_and_others_leave_it_for_last():
    prev = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    a = prev.grant("a", 1e4, 2, 0.0, pool_rate=2e4)
    assert not prev.fully_leased
    b = prev.grant("b", 1e4, 2, 0.0, pool_rate=2e4)
    assert prev.fully_leased  # what Lease.last tells b: prepare the next iteration after submitting
    prev.grant("c", 1e4, 3, 10.0)  # nothing free: a backup of a straggler, never an affine range
    assert prev.first_ranges() == {"a": (a.start, a.stop), "b": (b.start, b.stop)}
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024), affinity=prev.first_ranges())
    # b asks first but gets its own range, then a gets its own: each prepared exactly that.
    assert (lambda r: (r.start, r.stop))(book.grant("b", 1e4, 2, 0.0, pool_rate=2e4)) == (150, 300)
    assert (lambda r: (r.start, r.stop))(book.grant("a", 1e4, 2, 0.0, pool_rate=2e4)) == (0, 150)
    assert book.counts["affine"] == 2
    # A newcomer takes what no one expects before anyone's range.
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024), affinity={"a": (0, 100)})
    r = book.grant("new", 1e4, 2, 0.0, pool_rate=2e4)
    assert (r.start, r.stop) == (100, 250)
    r = book.grant("new2", 1e4, 2, 0.0, pool_rate=2e4)
    assert (r.start, r.stop) == (250, 300)
    r = book.grant("new3", 1e4, 2, 0.0, pool_rate=2e4)  # only a's range is left: taken, a is not waited for
    assert (r.start, r.stop) == (0, 100)
    assert book.grant("a", 1e4, 2, 0.0, pool_rate=2e4) is None and book.counts["affine"] == 0


def test_affinity_is_not_offered_when_taken_or_far_from_the_lease_size():
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024), affinity={"a": (0, 150), "b": (150, 300)})
    book.grant("c", 1e4, 3, 0.0, pool_rate=3e4)  # c takes [0, 100): nothing else was unexpected
    r = book.grant("a", 1e4, 3, 0.0, pool_rate=3e4)
    assert r.start == 100 and book.counts["affine"] == 0  # a's range is no longer whole
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024), affinity={"a": (0, 150)})
    r = book.grant("a", 40.0, 1, 0.0, pool_rate=40.0)  # a's rate now gives 10-sample leases
    assert (r.start, r.stop) == (0, 10) and book.counts["affine"] == 0
    # Nor beyond the message-size guard.
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=100), affinity={"a": (0, 110)})
    assert book.grant("a", 1e6, 1, 0.0, pool_rate=1e6).stop == 100 and book.counts["affine"] == 0
    # Out-of-range affinity (another M) is ignored.
    book = LeaseBook(M=100, n=2, policy=LeasePolicy(max_size=1024), affinity={"a": (50, 150)})
    assert book.grant("a", 1e4, 1, 0.0, pool_rate=1e4).start == 0


def test_no_crumbs_a_small_remainder_joins_the_lease_and_affine_gaps_are_closed():
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    a = book.grant("a", 1.0e4, 2, 0.0, pool_rate=3e4)  # share 100
    b = book.grant("b", 1.9e4, 2, 0.0, pool_rate=3e4)  # share 190: 10 would be left, so it takes them
    assert (a.start, a.stop, b.start, b.stop) == (0, 100, 100, 300)
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024), affinity={"a": (3, 140), "b": (150, 290)})
    assert book.affinity == {"a": (0, 150), "b": (150, 300)}
    # The cap holds however small the remainder.
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=100))
    assert book.grant("a", 1e6, 1, 0.0, pool_rate=1e6).stop == 100


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["grant", "accept", "expire", "drop"]), st.integers(0, 3), st.floats(0, 200)), max_size=80))
def test_any_interleaving_fills_each_index_at_most_once_and_can_always_finish(ops):
    book = LeaseBook(M=23, n=1, policy=POLICY)
    now, outstanding, writes = 0.0, [], np.zeros(23, int)
    for op, w, rate in ops:
        now += 0.3
        if op == "grant":
            rec = book.grant(f"w{w}", rate, 4, now)
            if rec is not None:
                outstanding.append(rec)
        elif op == "accept" and outstanding:
            rec = outstanding.pop(w % len(outstanding))
            before = book.filled.copy()
            book.accept(rec, rec.start, *results(rec, n=1))
            writes += book.filled & ~before
        elif op == "expire":
            book.expire(now + 5)
        elif op == "drop":
            book.drop_worker(f"w{w}")
        assert np.all(book.cover >= 0)
    assert np.all(writes <= 1)
    # Whatever happened, fresh workers can finish the batch.
    for _ in range(100):
        if book.complete:
            break
        book.expire(now + 1e9)
        rec = book.grant("fresh", 0.0, 1, now)
        if rec is not None:
            book.accept(rec, rec.start, *results(rec, n=1))
    assert book.complete


def test_backups_only_of_stragglers():
    book = LeaseBook(M=4, n=1, policy=LeasePolicy(first_size=4, max_size=4, backup_factor=1.5, min_deadline_s=10.0))
    a = book.grant("w1", 8.0, 1, now=0.0)  # 2 samples at 8/s: expected 0.25 s, a straggler after 0.375 s
    b = book.grant("w1", 8.0, 1, now=0.0)
    assert book.grant("w2", 8.0, 2, now=0.3) is None  # on time: no copy burns w2's core
    backup = book.grant("w2", 8.0, 2, now=0.4)
    assert backup is not None and backup.backup_of == a.lease and b.lease != a.lease


def test_pool_rate_counts_working_workers_and_ignores_made_up_ids():
    from coordinator.state import Workers

    c = Workers()
    c.tokens = {"a", "b"} | {f"ghost-{i}" for i in range(2000)}  # tokens anyone can declare
    c.working = {"a", "b"}  # those that had results accepted
    assert c.active("a") == {"a", "b"} and c.active("new") == {"a", "b", "new"}
    assert c.pool_rate("a", 100.0, c.active("a")) == 200.0  # b not measured yet: counted at a's rate
    assert c.pool_rate("b", 300.0, c.active("b")) == 400.0
    # A request under an id with no liveliness token is sized against the working pool, and not remembered.
    assert c.pool_rate("nobody", 1e6, c.active("nobody")) == (100.0 + 300.0 + 1e6) * 3 / 3
    assert "nobody" not in c.rates and set(c.rates) == {"a", "b"}
    assert c.pool_rate("a", 0.0, c.active("a")) == 400.0  # an unknown rate keeps the last measured one


def test_a_worker_waiting_for_work_counts_but_made_up_askers_only_as_many_as_work():
    from coordinator.state import Workers

    c = Workers()
    c.tokens = {"a", "late"} | {f"ghost-{i}" for i in range(2000)}
    c.working = {"a"}
    # "late" joined and asked in the last batch, got nothing (a had taken it all): it counts now, so a
    # leaves it a share (before: _active("a") == {"a"}, a's leases took every batch, "late" starved).
    c.asking_before = {"late": None}
    assert c.active("a") == {"a", "late"}
    # Its rate is the one of its first, compiling lease, or a claim: counted at the mean of the
    # working workers instead (before: a's share was M x 1.2e4 / (1.2e4 + 2), the whole batch).
    c.rates = {"a": 1.2e4, "late": 2.0}
    assert c.pool_rate("a", 1.2e4, c.active("a")) == 2.4e4
    book = LeaseBook(M=300, n=2, policy=LeasePolicy(max_size=1024))
    lease = book.grant("a", 1.2e4, len(c.active("a")), 0.0, c.pool_rate("a", 1.2e4, c.active("a")))
    assert (lease.start, lease.stop) == (0, 150)
    # 2000 ids asking for leases count as at most as many as the workers with results, the first to ask
    # (ids cannot be chosen to come first), and their claimed rates do not enter the pool.
    c.asking = {f"ghost-{i}": None for i in range(2000)}
    c.rates.update({f"ghost-{i}": 1e12 for i in range(2000)})
    assert c.active("a") == {"a", "late"}
    assert c.pool_rate("a", 1.2e4, c.active("a")) == 2.4e4
    c.working = set()
    assert c.active("new") == {"new", "late"}  # nobody works yet: the asker and the first waiting


def test_check_submit_binds_a_lease_to_its_holder_and_key():
    """check_submit (pure): the holder's id and the key of its lease, then gains and costs."""
    import secrets as _secrets

    from coordinator.leases import check_submit
    from protocol import Submit
    from protocol.messages import LEASE_KEY_HEX

    book = LeaseBook(16, 2, LeasePolicy(first_size=8, max_size=8))
    rec, other = book.grant("w", 1e6, 1, now=0.0), book.grant("v", 1e6, 2, now=0.0)
    assert len(rec.key) == len(other.key) == LEASE_KEY_HEX and rec.key != other.key  # 128 random bits each
    xi = np.zeros((8, 2))

    def sub(**kw):
        base = dict(run="r", it=0, lease=rec.lease, worker="w", start=0, stop=8, xi=xi, costs=np.ones(8),
                    collided=np.zeros(8, bool), sim_s=0.1, key=rec.key)
        return Submit(**{**base, **kw})

    def check(s, quarantined=()):
        return check_submit(s, book.known(s.lease), quarantined=set(quarantined), n=2, expected=lambda: xi, b=2.0)

    assert check(sub()) is None
    assert check(sub(worker="thief"))[0] == "not_holder"
    assert check(sub(key=_secrets.token_hex(16)))[0] == "not_holder"
    assert check(sub(key=""))[0] == "not_holder"
    assert check(sub(), quarantined={"w"})[0] == "quarantined"
    assert check(sub(lease=rec.lease + 99))[0] == "unknown_lease"
    assert check(sub(xi=xi + 1))[0] == "forged_gains"
    assert check(sub(costs=np.full(8, 3.0)))[0] == "cost_out_of_bound"
    assert check(sub(collided=np.ones(8, bool)))[0] == "collision_below_b"
    k = other.stop - other.start
    theirs = dict(lease=other.lease, start=other.start, stop=other.stop, xi=np.zeros((k, 2)), costs=np.ones(k), collided=np.zeros(k, bool))
    assert check(sub(**theirs, worker="v"))[0] == "not_holder"  # w's key on v's lease
