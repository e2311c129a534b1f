"""The ledger of claims (coordinator/ledger.py): numbers and seed blocks handed out once, a pending
reservation taken up only by the same request, the budget rule, a file refused when edited, two
processes at once; and the point of it all, with known truth through the real claim code: a user who
certifies 20 gain vectors and keeps the best still holds the joint level, where one delta per claim
(the old behaviour) does not."""
from __future__ import annotations

import json
import math
import multiprocessing as mp

import numpy as np
import pytest
from scipy.stats import binomtest

from coordinator import certification, ledger
from coordinator.certification import Samples, Targets
from props.sampling import FixedGains, context_seeds


def test_the_rule_spends_at_most_delta_over_any_number_of_claims():
    delta = 0.05
    assert ledger.delta_of(1, delta) == pytest.approx(delta * 6 / math.pi**2)
    assert ledger.spent(range(1, 10_001), delta) < delta
    assert ledger.spent(range(1, 10_001), delta) == pytest.approx(delta, rel=1e-3)
    assert ledger.delta_of(20, delta) == pytest.approx(delta * 6 / (math.pi**2 * 400))


def test_each_reservation_gets_the_next_number_and_fresh_blocks_unless_it_is_the_same_pending_request():
    led = ledger.Ledger("r", 0.05, first_iteration=12)
    led, a = led.reserve("A", 2)
    assert (a.number, a.blocks, a.status) == (1, (0, 2), ledger.RESERVED)
    # The same request, not yet claimed (the coordinator was stopped): the same number and blocks.
    again, a2 = led.reserve("A", 2)
    assert again is led and a2 == a
    led, b = led.reserve("B", 3)
    assert (b.number, b.blocks) == (2, (2, 5))
    led = led.claim(1, [0, 1], "certificates/0001.json", "0" * 64, "x")
    # Claimed: the same request again gets that claim back (nothing drawn, nothing spent); another
    # request is a new claim on new seeds.
    again, a3 = led.reserve("A", 2)
    assert again is led and (a3.number, a3.status) == (1, ledger.CLAIMED)
    led, c = led.reserve("C", 2)
    assert (c.number, c.blocks) == (3, (5, 7))
    assert led.iteration(c.blocks[0]) == 17
    assert led.joint_level() == pytest.approx(1 - ledger.delta_of(1, 0.05))
    with pytest.raises(ValueError, match="made already"):
        led.claim(1, [0], "f", "0" * 64, "")
    with pytest.raises(ValueError, match="outside its reservation"):
        led.claim(2, [9], "f", "0" * 64, "")


def test_the_file_round_trips_and_an_edited_one_is_refused_by_name(tmp_path):
    led, e = ledger.reserve(tmp_path, "r", 0.05, 7, {"targets": ["x"]}, 2)
    assert ledger.read(tmp_path) == led
    path = tmp_path / ledger.LEDGER
    data = json.loads(path.read_text())
    data["claims"][0]["delta"] = 0.05  # a bigger share than the rule gives, re-hashed or not
    path.write_text(json.dumps(data))
    with pytest.raises(ledger.LedgerError, match="ledger.json.*SHA-256"):
        ledger.read(tmp_path)
    body = {k: v for k, v in data.items() if k != "sha256"}
    data["sha256"] = __import__("hashlib").sha256(ledger._canonical(body)).hexdigest()
    path.write_text(json.dumps(data))
    with pytest.raises(ledger.LedgerError, match="the rule gives"):
        ledger.read(tmp_path)


def test_a_run_certified_before_the_ledger_never_draws_its_blocks_again(tmp_path):
    (tmp_path / "certificate.json").write_text("{}")
    _, e = ledger.reserve(tmp_path, "r", 0.05, 7, {"x": 1}, 2)
    assert e.blocks == (2, 4) and e.number == 1


def _reserve_many(run_dir: str, tag: str, n: int, out) -> None:
    got = []
    for k in range(n):
        _, e = ledger.reserve(run_dir, "r", 0.05, 3, {"who": tag, "k": k}, 2)
        got.append((e.number, e.blocks))
    out.put(got)


@pytest.mark.timeout(300)
def test_two_processes_reserving_at_once_get_distinct_numbers_and_disjoint_blocks(tmp_path):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_reserve_many, args=(str(tmp_path), tag, 15, q)) for tag in "ab"]
    for p in procs:
        p.start()
    got = q.get(timeout=200) + q.get(timeout=200)  # spawned interpreters import numpy, scipy: slow on a loaded host
    for p in procs:
        p.join(30)
    numbers = sorted(n for n, _ in got)
    assert numbers == list(range(1, 31))
    blocks = sorted(b for _, b in got)
    assert all(hi == lo2 for (_, hi), (lo2, _) in zip(blocks, blocks[1:]))  # consecutive, no overlap
    assert ledger.read(tmp_path).next_block == 60


# ---- certificate shopping, with known truth, through the real claim code ---------------------------

B, Q, K, CANDIDATES, REPS, DELTA = 10.0, 0.3, 120, 20, 1000, 0.05


def _stand_in(seed: int, it: int, k: int) -> Samples:
    """A target whose cost is b Bernoulli(Q) (a collision), drawn from the block's context seeds."""
    seeds = context_seeds(seed, it, np.arange(k), "certify")
    u = (seeds >> np.uint64(11)).astype(np.float64) * 2.0**-53
    hit = u < Q
    return Samples(np.zeros((k, 1)), seeds, np.where(hit, B, 0.0), hit, np.full(k, it), np.arange(k),
                   np.ones(k, bool), np.ones(k, bool))


def _shop(seed: int, budget: bool) -> tuple[bool, bool]:
    """One user: CANDIDATES certifications of equally good gain vectors, each the next claim of the run
    (budget=True: the ledger's delta_j and fresh blocks; False: the old behaviour, delta for each claim
    on fresh samples). Returns (the kept one, the smallest cost bound, holds; all claims hold)."""
    led = ledger.Ledger(f"shop-{seed}", DELTA, first_iteration=5)
    kept, every = None, True
    for c in range(CANDIDATES):
        tgts = Targets([("controller", FixedGains(np.array([float(c)])))])
        led, entry = led.reserve(ledger.fingerprint(certification.request(tgts, K, 1.0)), 1)
        d = entry.delta if budget else DELTA
        share = certification.shares(d, len(tgts), 1.0)
        s = _stand_in(seed, led.iteration(entry.blocks[0]), K)
        t = certification.claim("controller", tgts[0].plan, s, B, share, ["k"], 1.0, 0, [])
        led = led.claim(entry.number, [entry.blocks[0]], "f", "0" * 64, "")
        holds = t["cost_bound"] >= Q * B and t["collision_bound"] >= Q
        every &= holds
        if kept is None or t["cost_bound"] < kept[0]:
            kept = (t["cost_bound"], holds)
    return kept[1], every


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_keeping_the_best_of_20_certified_gain_vectors_holds_at_the_joint_level_and_one_delta_per_claim_does_not():
    joint = 1 - ledger.spent(range(1, CANDIDATES + 1), DELTA)
    new = [_shop(seed, True) for seed in range(REPS)]
    best_holds = sum(k for k, _ in new)
    all_hold = sum(e for _, e in new)
    p_best = binomtest(best_holds, REPS, 1 - DELTA, alternative="less").pvalue
    p_all = binomtest(all_hold, REPS, joint, alternative="less").pvalue
    # The power check: the same users with delta per claim keep a false claim far more often than delta.
    old = [_shop(seed, False) for seed in range(REPS // 4)]
    old_best = sum(k for k, _ in old)
    p_old = binomtest(old_best, len(old), 1 - DELTA, alternative="less").pvalue
    print(f"\nledger: the kept claim holds in {best_holds}/{REPS} (p = {p_best:.3g}), all {CANDIDATES} hold in "
          f"{all_hold}/{REPS} (joint level {joint:.4f}, p = {p_all:.3g}); delta per claim: the kept one holds in "
          f"{old_best}/{len(old)} (p = {p_old:.3g})")
    assert p_best > 1e-3 and p_all > 1e-3
    assert p_old < 1e-6
    # Two claims of the same run never drew the same seed.
    led = ledger.Ledger("x", DELTA, 5)
    seen = set()
    for c in range(CANDIDATES):
        led, e = led.reserve(str(c), 1)
        s = context_seeds(0, led.iteration(e.blocks[0]), np.arange(K), "certify")
        assert seen.isdisjoint(s.tolist())
        seen |= set(s.tolist())


def test_with_a_state_key_the_ledger_is_signed_and_a_resealed_one_is_refused(tmp_path):
    import hashlib

    from coordinator import checkpoint as ckpt

    ckpt.state_key(tmp_path, create=True)
    led, e = ledger.reserve(tmp_path, "r", 0.05, 7, {"x": 1}, 2)
    path = tmp_path / ledger.LEDGER
    data = json.loads(path.read_text())
    assert data["signature"]["alg"] == "HMAC-SHA-256" and ledger.read(tmp_path) == led
    # Rewritten and re-hashed by someone without the key: a claim's blocks moved back onto used seeds.
    data["next_block"] = 0
    body = {k: v for k, v in data.items() if k != "sha256"}
    data["sha256"] = hashlib.sha256(ledger._canonical(body)).hexdigest()
    path.write_text(json.dumps(data))
    with pytest.raises(ledger.LedgerError, match="signature does not match"):
        ledger.read(tmp_path)
    # An auditor without the key still reads it (and re-checks every claim itself), but the rule holds.
    with pytest.raises(ledger.LedgerError, match="pass next_block"):
        ledger.read(tmp_path, signed=False)
    del data["signature"]
    body = {k: v for k, v in data.items() if k != "sha256"}
    data["sha256"] = hashlib.sha256(ledger._canonical(body)).hexdigest()
    path.write_text(json.dumps(data))
    with pytest.raises(ledger.LedgerError, match="not signed"):
        ledger.read(tmp_path)


def _reseal(path, data, key=None) -> None:
    """The ledger file rewritten as someone would who re-hashes it: signed with `key` (their own) or not."""
    import hashlib

    data = {k: v for k, v in data.items() if k not in ("sha256", "signature")}
    if key is not None:
        data["signature"] = {"alg": "HMAC-SHA-256", "key_id": key.id}
        data["signature"]["hmac"] = key.sign(ledger._mac_message(data))
    data["sha256"] = hashlib.sha256(ledger._canonical(data)).hexdigest()
    path.write_text(json.dumps(data))


def _run_with_key_file(tmp_path, endpoint, run_in_thread, certify_samples: int):
    """A short certified quadratic run whose state key is a file outside its run directory
    (--state-key FILE): (the key's file, the key, the run directory, the run's final record)."""
    import os

    from coordinator import checkpoint as ckpt
    from coordinator.config import RunConfig
    from coordinator.leases import LeasePolicy

    key_file = tmp_path / "keys" / "run.key"
    key = ckpt.create_state_key(key_file)
    run_dir = tmp_path / "run"
    cfg = RunConfig(task="quadratic", M=20, L=2, seed=11, max_iterations=2, bound_threshold=1e-9, certify_samples=certify_samples,
                    run_id="k-" + os.urandom(3).hex(), run_dir=str(run_dir), listen=(endpoint,), local_workers=1,
                    lease=LeasePolicy(min_deadline_s=3.0), link_lease_ms=1000, state_key=str(key_file))
    return key_file, key, run_dir, run_in_thread(cfg).join(150)


@pytest.mark.timeout(180)
def test_a_run_with_state_key_file_signs_its_ledger_with_that_key_and_a_ledger_resealed_without_it_is_refused(
        tmp_path, endpoint, run_in_thread):
    """--state-key FILE (outside the run directory) signs the checkpoint manifests, and now the ledger
    of claims too: before, the ledger looked for RUN_DIR/state.key only, found none, and was written
    unsigned, so anyone could rewrite it (move next_block back onto drawn seeds) and re-hash it."""
    import io

    from coordinator import checkpoint as ckpt
    from coordinator import verify

    key_file, key, run_dir, result = _run_with_key_file(tmp_path, endpoint, run_in_thread, certify_samples=100)
    assert result["certificate"]["claim"] == 1
    assert not (run_dir / ckpt.STATE_KEY).exists()  # the key stays where it was given: none made in the run directory
    manifest = json.loads((run_dir / ckpt.CHECKPOINT).read_text())
    path = run_dir / ledger.LEDGER
    data = json.loads(path.read_text())
    # The ledger is signed with the checkpoint's key, and reads back with it (the run's, found through
    # its settings, as `props-coord certify` and --resume find it, or given).
    assert data["signature"]["key_id"] == key.id == manifest["signature"]["key_id"]
    assert data["signature"]["hmac"] == key.sign(ledger._mac_message({k: v for k, v in data.items() if k != "sha256"}))
    assert ledger.run_key(run_dir).secret == key.secret
    led = ledger.read(run_dir)
    assert [e.number for e in led.claimed] == [1] and ledger.read(run_dir, key=key) == led
    out = io.StringIO()
    assert verify.main(run_dir, 10, out=out) == 0, out.getvalue()
    # Resealed by someone without the key: the claim's seeds handed out again, the file re-hashed.
    moved = {**data, "next_block": 0}
    _reseal(path, moved)  # unsigned
    with pytest.raises(ledger.LedgerError, match=f"not signed, but this run has a state key \\({key_file}\\)") as e:
        ledger.read(run_dir)
    assert str(path) in str(e.value)  # refused by name
    _reseal(path, moved, ckpt.create_state_key(tmp_path / "mine.key"))  # signed with a key of their own
    with pytest.raises(ledger.LedgerError, match="names another key"):
        ledger.read(run_dir)
    # Nor does dropping the setting that names the key help: a signed ledger with no key at hand is refused.
    _reseal(path, data | {"next_block": 0}, ckpt.create_state_key(tmp_path / "again.key"))
    config = json.loads((run_dir / ckpt.CONFIG).read_text())
    config["config"]["state_key"] = ""
    (run_dir / ckpt.CONFIG).write_text(json.dumps(config))
    with pytest.raises(ledger.LedgerError, match="no key is at hand"):
        ledger.read(run_dir)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_props_coord_certify_takes_a_state_key_moved_since_the_run(tmp_path, endpoint, run_in_thread):
    """The run's --state-key FILE moved elsewhere: `props-coord certify` without the key is refused,
    naming the file it looked for and how to give it; with --state-key NEW it signs its claim with it."""
    import subprocess
    import sys

    from coordinator import checkpoint as ckpt
    from helpers import free_port

    key_file, key, run_dir, result = _run_with_key_file(tmp_path, endpoint, run_in_thread, certify_samples=40)
    assert result["certificate"]["claim"] == 1
    moved = tmp_path / "vault" / "run.key"
    moved.parent.mkdir()
    key_file.rename(moved)
    command = [sys.executable, "-m", "coordinator.cli", "certify", str(run_dir), "--gains", "mean", "--certify-samples", "60",
               "--listen", f"tcp/127.0.0.1:{free_port()}", "--local-workers", "1"]
    refused = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert refused.returncode != 0 and str(key_file) in refused.stderr and "--state-key" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr
    done = subprocess.run([*command, "--state-key", str(moved)], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    led = ledger.read(run_dir, key=ckpt.load_state_key(moved))  # checked against the key: signed with it
    assert [e.number for e in led.claimed] == [1, 2]
    assert json.loads((run_dir / ledger.LEDGER).read_text())["signature"]["key_id"] == key.id


def test_the_ledger_finds_the_run_key_through_the_copy_of_a_damaged_config_and_refuses_when_neither_reads(tmp_path):
    from coordinator import checkpoint as ckpt

    key = ckpt.create_state_key(tmp_path / "elsewhere.key")
    (tmp_path / ckpt.CONFIG_COPY).parent.mkdir(parents=True)
    (tmp_path / ckpt.CONFIG_COPY).write_text(json.dumps({"config": {"state_key": str(key.path)}}))
    (tmp_path / ckpt.CONFIG).write_text("{}")  # damaged: the copy names the key
    assert ledger.run_key(tmp_path).secret == key.secret
    led, _ = ledger.reserve(tmp_path, "r", 0.05, 7, {"x": 1}, 2)
    assert json.loads((tmp_path / ledger.LEDGER).read_text())["signature"]["key_id"] == key.id
    assert ledger.read(tmp_path, key=key) == led
    (tmp_path / ckpt.CONFIG_COPY).write_text("not json")
    with pytest.raises(ledger.LedgerError, match=f"{tmp_path / ckpt.CONFIG}: unreadable"):
        ledger.read(tmp_path)
