"""The ledger of a run's claims: every certification draws seed blocks no earlier one used and spends
part of one error budget, so that all claims ever made for a run hold jointly.

A certification of a run (the run's own after its stopping rule, and every later `props-coord
certify`) is claim number j = 1, 2, ... and may fail with probability at most

    delta_j = delta * 6 / (pi^2 j^2),        sum_j delta_j = delta                    (RULE)

(split over its bounds by certification.py), so by the union bound every claim ever made for the run
holds together with probability >= 1 - sum_{claimed j} delta_j >= 1 - delta. docs/algorithms.md
("A ledger of claims") says why this rule. A claim's samples come from its own seed blocks: block k
is the certification batch of iteration `first_iteration + k` (props.sampling's "certify" streams,
which no training batch uses), and blocks are handed out once, in order, never again. The target of
claim j is fixed before its blocks are drawn, and the blocks are independent of everything before,
so each claim holds at its own level whatever was chosen from the earlier ones (a user who certifies
20 gain vectors and keeps the best is covered: tests/test_ledger.py).

On disk, in the run directory (docs/run-directory.md):

    certificates/ledger.json   this file's Ledger: the budget, the rule, the next free block and
                               every claim (reserved or claimed, its blocks, its delta_j, its file
                               and that file's SHA-256), with the SHA-256 of its own body and, when
                               the run has a state key, an HMAC-SHA-256 of it: a ledger rewritten
                               without the key is refused. The key is the checkpoint's (run_key):
                               the file the run's --state-key names, else RUN_DIR/state.key
    certificates/.lock         flock'd around every read-modify-write (two `certify` at once get
                               two numbers and disjoint blocks)

A reservation is made before any sample is drawn. One that was never claimed (the coordinator was
stopped) is taken up again by a certification of the very same request (its `fingerprint`), which
draws the same samples and so can only reach the same result: resuming cannot be used to shop; a
request already claimed gets that claim's certificate back, and nothing is drawn. Any other request
gets the next number and fresh blocks; an abandoned number stays spent.
"""
from __future__ import annotations

import fcntl
import hashlib
import hmac
import json
import math
import os
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

from . import checkpoint as ckpt

DIRECTORY = "certificates"
LEDGER = f"{DIRECTORY}/ledger.json"
LOCK = f"{DIRECTORY}/.lock"
LATEST = f"{DIRECTORY}/latest.json"
FORMAT, VERSION = "props-ledger", 1
RULE = "delta_j = delta * 6 / (pi^2 j^2)"
RESERVED, CLAIMED = "reserved", "claimed"


class LedgerError(ckpt.CheckpointError):
    """A ledger that is not exactly what was written (edited, torn, another format): refused by name."""


def delta_of(number: int, delta: float) -> float:
    """delta_j of claim `number` (1-based) under RULE."""
    if isinstance(number, bool) or not isinstance(number, int) or number < 1:
        raise ValueError(f"a claim number is an integer >= 1, got {number!r}")
    return delta * 6.0 / (math.pi**2 * number**2)


def spent(numbers, delta: float) -> float:
    """sum of delta_j over the claim numbers given."""
    return float(sum(delta_of(j, delta) for j in numbers))


def file_of(number: int, ext: str = "json") -> str:
    """certificates/NNNN.json (ext "npz": its samples), relative to the run directory."""
    return f"{DIRECTORY}/{number:04d}.{ext}"


def fingerprint(request: dict) -> str:
    """SHA-256 of a request's canonical JSON: what is certified, on how many samples, how."""
    return hashlib.sha256(_canonical(request)).hexdigest()


@dataclass(frozen=True)
class Entry:
    """One claim of the ledger. blocks: [first, stop) block numbers it may draw (iterations
    first_iteration + k); used: the blocks its certificate actually drew (sequential certification
    stops early), set when claimed. file, sha256: its certificate file and that file's hash."""

    number: int
    status: str
    fingerprint: str
    blocks: tuple[int, int]
    delta: float
    used: tuple[int, ...] = ()
    file: str | None = None
    sha256: str | None = None
    summary: str = ""

    def to_data(self) -> dict:
        return {"number": self.number, "status": self.status, "fingerprint": self.fingerprint, "blocks": list(self.blocks),
                "delta": self.delta, "used": list(self.used), "file": self.file, "sha256": self.sha256, "summary": self.summary}

    @classmethod
    def from_data(cls, d: dict) -> "Entry":
        return cls(int(d["number"]), str(d["status"]), str(d["fingerprint"]), (int(d["blocks"][0]), int(d["blocks"][1])),
                   float(d["delta"]), tuple(int(b) for b in d.get("used", ())), d.get("file"), d.get("sha256"),
                   str(d.get("summary", "")))


@dataclass(frozen=True)
class Ledger:
    """A run's claims as a value: reserve and claim return new ledgers (the file is written by the
    functions below, under the lock). first_iteration: block 0's certification iteration (the
    final iteration + 2: the look-ahead batch i + 1 may have been published and abandoned)."""

    run: str
    delta: float
    first_iteration: int
    next_block: int = 0
    entries: tuple[Entry, ...] = ()
    note: str = ""

    def iteration(self, block: int) -> int:
        return self.first_iteration + block

    def reserve(self, fp: str, blocks: int) -> tuple["Ledger", Entry]:
        """The entry a certification of request `fp` drawing up to `blocks` blocks uses: the claim
        already made for that very request (nothing is drawn: the same request gets the same
        certificate, so asking again cannot shop), else its pending reservation (the same blocks: the
        same samples), else the next number with the next `blocks` unused blocks."""
        if blocks < 1:
            raise ValueError(f"a certification draws at least one block, got {blocks}")
        for e in self.entries:
            if e.fingerprint == fp and e.blocks[1] - e.blocks[0] == blocks:
                return self, e
        number = len(self.entries) + 1
        e = Entry(number, RESERVED, fp, (self.next_block, self.next_block + blocks), delta_of(number, self.delta))
        return replace(self, next_block=self.next_block + blocks, entries=self.entries + (e,)), e

    def claim(self, number: int, used, file: str, sha256: str, summary: str) -> "Ledger":
        e = self.entry(number)
        if e.status != RESERVED:
            raise ValueError(f"claim {number} of run {self.run} was made already ({e.file})")
        used = tuple(int(b) for b in used)
        if not all(e.blocks[0] <= b < e.blocks[1] for b in used):
            raise ValueError(f"claim {number} drew blocks {used} outside its reservation {e.blocks}")
        done = replace(e, status=CLAIMED, used=used, file=file, sha256=sha256, summary=summary)
        return replace(self, entries=tuple(done if x.number == number else x for x in self.entries))

    def entry(self, number: int) -> Entry:
        for e in self.entries:
            if e.number == number:
                return e
        raise KeyError(f"run {self.run} has no claim {number}")

    @property
    def claimed(self) -> list[Entry]:
        return [e for e in self.entries if e.status == CLAIMED]

    def joint_level(self, upto: int | None = None) -> float:
        """1 - sum of delta_j over the claims made (those numbered <= upto): the probability with which
        they all hold together."""
        return 1.0 - spent([e.number for e in self.claimed if upto is None or e.number <= upto], self.delta)

    def to_data(self, key=None) -> dict:
        body = {"format": FORMAT, "version": VERSION, "run": self.run, "delta": self.delta, "rule": RULE,
                "first_iteration": self.first_iteration, "next_block": self.next_block,
                "claims": [e.to_data() for e in self.entries], "note": self.note}
        body["joint_level"] = self.joint_level()
        if key is not None:
            body["signature"] = {"alg": ckpt.SIGNATURE_ALG, "key_id": key.id}
            body["signature"]["hmac"] = key.sign(_mac_message(body))
        return {**body, "sha256": hashlib.sha256(_canonical(body)).hexdigest()}

    @classmethod
    def from_data(cls, data: dict, path: Path | str = LEDGER, key=None, signed: bool = True) -> "Ledger":
        """signed: with a state key, the ledger must carry its HMAC (False: an auditor without the
        key, who re-checks every claim itself)."""
        if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
            raise LedgerError(path, f"not a {FORMAT} version {VERSION} file")
        body = {k: v for k, v in data.items() if k != "sha256"}
        if hashlib.sha256(_canonical(body)).hexdigest() != data.get("sha256"):
            raise LedgerError(path, "its SHA-256 does not match its contents (edited or torn): refused")
        sig = body.get("signature")
        if signed and key is not None:
            if not isinstance(sig, dict) or not isinstance(sig.get("hmac"), str):
                raise LedgerError(path, f"not signed, but this run has a state key ({key.path}): written without it; refused")
            if not hmac.compare_digest(key.sign(_mac_message(body)), sig["hmac"]):
                if sig.get("key_id") != key.id:
                    raise LedgerError(path, f"its signature does not match the state key {key.path} (key id {key.id}): "
                                            f"it names another key (key id {sig.get('key_id')}); give that key, or it is forged")
                raise LedgerError(path, f"its signature does not match its contents and the state key {key.path}: "
                                        "rewritten without the key; refused")
        elif signed and sig is not None:
            # As for the checkpoint: a signed ledger read with no key at hand is not taken on trust,
            # or losing the key file (or the setting that names it) would switch the check off.
            key_id = sig.get("key_id") if isinstance(sig, dict) else None
            raise LedgerError(path, f"signed with a state key (key id {key_id}) and no key is at hand to check it: restore "
                                    f"{Path(path).parent.parent / ckpt.STATE_KEY}, or the file the run's --state-key names")
        if data.get("rule") != RULE:
            raise LedgerError(path, f"rule {data.get('rule')!r} is not {RULE!r}")
        try:
            ledger = cls(str(data["run"]), float(data["delta"]), int(data["first_iteration"]), int(data["next_block"]),
                         tuple(Entry.from_data(e) for e in data["claims"]), str(data.get("note", "")))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise LedgerError(path, f"malformed ({type(e).__name__}: {e})") from None
        ledger.check(path)
        return ledger

    def check(self, path: Path | str = LEDGER) -> None:
        """Numbers 1..n in order, each delta_j by the rule, blocks disjoint, in order and below next_block."""
        last = 0
        for k, e in enumerate(self.entries, 1):
            if e.number != k:
                raise LedgerError(path, f"claim {k} is numbered {e.number}")
            if not math.isclose(e.delta, delta_of(k, self.delta), rel_tol=1e-12):
                raise LedgerError(path, f"claim {k} has delta {e.delta}, the rule gives {delta_of(k, self.delta)}")
            if e.status not in (RESERVED, CLAIMED):
                raise LedgerError(path, f"claim {k} has status {e.status!r}")
            if not last <= e.blocks[0] < e.blocks[1] <= self.next_block:
                raise LedgerError(path, f"claim {k}'s blocks {e.blocks} overlap an earlier claim's or pass next_block")
            last = e.blocks[1]


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _mac_message(body: dict) -> bytes:
    """What the HMAC covers: the body but its sha256 and the MAC itself (the key id included)."""
    signed = {k: v for k, v in body.items() if k not in ("sha256", "signature")}
    if isinstance(body.get("signature"), dict):
        signed["signature"] = {k: v for k, v in body["signature"].items() if k != "hmac"}
    return b"props-ledger\0" + _canonical(signed)


class _RunKey:
    def __repr__(self) -> str:
        return "RUN_KEY"


RUN_KEY = _RunKey()  # the key argument's default: run_key(run_dir)


def run_key(run_dir: Path | str):
    """The state key the run's checkpoint manifests are signed with, or None: the file its settings
    name (--state-key FILE, in config.json: what --resume and `props-coord certify` take up, as the
    checkpoint does), else RUN_DIR/state.key where there is one. config.json's copy in the checkpoint
    stands in for a damaged config.json; neither readable is refused by name (they say where the key
    is). A key file that is refused is refused here too."""
    run_dir = Path(run_dir)
    copies = [run_dir / name for name in (ckpt.CONFIG, ckpt.CONFIG_COPY) if (run_dir / name).is_file()]
    file, why = None, None
    for path in copies:
        try:
            file = json.loads(path.read_bytes())["config"].get("state_key") or None
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            why = why or LedgerError(path, f"unreadable ({type(e).__name__}: {e}): it names the run's state key, which "
                                           f"signs {LEDGER}")
            continue
        if file is not None and not isinstance(file, str):
            raise LedgerError(path, f"its state_key is {file!r}, not a file name")
        why = None
        break
    if why is not None:
        raise why
    return ckpt.state_key(run_dir, file)


def key_of(run_dir: Path | str, state_key: str | None):
    """The key a command signs the ledger with: the file it was given (--state-key FILE, the run's
    setting as resumed or certified now: a key moved since the run began), else the run's own
    (RUN_KEY: what its config.json names, else RUN_DIR/state.key)."""
    return ckpt.state_key(run_dir, state_key) if state_key else RUN_KEY


def _key(run_dir: Path, key):
    return run_key(run_dir) if key is RUN_KEY else key


# ---- the file, under its lock ------------------------------------------------------------------------


@contextmanager
def locked(run_dir: Path | str):
    """An exclusive flock on certificates/.lock for a read-modify-write of the ledger."""
    path = Path(run_dir) / LOCK
    with ckpt.writing(Path(run_dir), path, None):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def read(run_dir: Path | str, signed: bool = True, key=RUN_KEY) -> Ledger | None:
    """The run's ledger, None when it has none; LedgerError when it is not exactly what was written
    (signed=False: its HMAC is not required, for an auditor without the run's state key). key: the
    state key (default: the run's, run_key; None: none)."""
    path = Path(run_dir) / LEDGER
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_bytes())
    except ValueError as e:
        raise LedgerError(path, f"not valid JSON ({e})") from None
    return Ledger.from_data(data, path, key=_key(Path(run_dir), key) if signed else None, signed=signed)


def write(run_dir: Path | str, ledger: Ledger, key=RUN_KEY) -> None:
    ckpt.write_json(Path(run_dir) / LEDGER, ledger.to_data(key=_key(Path(run_dir), key)))


def _fresh(run_dir: Path, run: str, delta: float, first_iteration: int) -> Ledger:
    # A certificate.json written before the ledger existed drew blocks 0 and 1 (batches i + 2 and
    # i + 3), perhaps several times: they are never drawn again, and those claims are not counted.
    if (run_dir / "certificate.json").is_file():
        return Ledger(run, delta, first_iteration, 2, (), note="certificate.json predates the ledger: its claims "
                      "(blocks 0-1) are outside the joint level and their seeds are never drawn again")
    return Ledger(run, delta, first_iteration)


def reserve(run_dir: Path | str, run: str, delta: float, first_iteration: int, request: dict,
            blocks: int, key=RUN_KEY) -> tuple[Ledger, Entry]:
    """Under the lock: the entry for `request` (a new number and fresh blocks, or its own pending
    reservation), written to the ledger before any sample is drawn."""
    run_dir = Path(run_dir)
    key = _key(run_dir, key)
    with locked(run_dir):
        ledger = read(run_dir, key=key) or _fresh(run_dir, run, delta, first_iteration)
        if ledger.run != run or ledger.first_iteration != first_iteration or ledger.delta != delta:
            raise LedgerError(run_dir / LEDGER, f"is the ledger of run {ledger.run!r} (delta {ledger.delta}, first "
                              f"iteration {ledger.first_iteration}), not of {run!r} (delta {delta}, {first_iteration})")
        new, entry = ledger.reserve(fingerprint(request), blocks)
        if new is not ledger:
            write(run_dir, new, key)
        return new, entry


def commit(run_dir: Path | str, number: int, used, file: str, sha256: str, summary: str, key=RUN_KEY) -> Ledger:
    """Under the lock: claim `number` made, in `file` (its SHA-256), drawing blocks `used`."""
    run_dir = Path(run_dir)
    key = _key(run_dir, key)
    with locked(run_dir):
        ledger = read(run_dir, key=key)
        if ledger is None:
            raise LedgerError(run_dir / LEDGER, "is missing: a claim needs its reservation")
        new = ledger.claim(number, used, file, sha256, summary)
        write(run_dir, new, key)
        return new
