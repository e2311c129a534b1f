"""deploy/: what can be checked on a machine with no network, no container daemon and no cluster.

Zenoh profiles parse and open; make-certs.sh makes what zenoh accepts; the systemd units pass
systemd-analyze; the manifests are well-formed and consistent; and every command line written in
deploy/ (README, units, manifests, Containerfile, profile comments) parses with the real CLIs.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from coordinator import checkpoint
from protocol import bus

pytestmark = pytest.mark.timeout(30)

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
PROFILES = sorted((DEPLOY / "zenoh").glob("*.json5"))
MAKE_CERTS = DEPLOY / "certs" / "make-certs.sh"
MAKE_SECURE = DEPLOY / "make-secure.py"
CERT_FILES = {"ca.pem", "router.pem", "router-key.pem", "coordinator.pem", "coordinator-key.pem",
              "worker.pem", "worker-key.pem", "observer.pem", "observer-key.pem", "operator.pem", "operator-key.pem"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def as_dict(conf: zenoh.Config) -> dict:
    return json.loads(str(conf))


# ---- the real CLIs ------------------------------------------------------------------------------


def pending_parser(command: str):
    """The options of a props-coord command whose functions exist (coordinator/router.py:
    serve_router; coordinator/control.py: stop_run) but which the CLI does not have yet: the wiring
    asked of the CLI, so that deploy/ can name the command it will be. Once the CLI has the command,
    its real options are checked instead."""
    import argparse

    p = argparse.ArgumentParser(prog=f"props-coord {command}", exit_on_error=False)
    p.add_argument("--zenoh-config", dest="zenoh_config")
    if command == "router":
        p.add_argument("--listen", "-l", action="append", dest="listen")
    else:  # stop RUN
        p.add_argument("run")
        p.add_argument("--connect", "-c", action="append", dest="connect")
        p.add_argument("--by")
        p.add_argument("--reason")
        p.add_argument("--timeout", type=float)
    return p


PENDING = ("router", "stop")


def parse_cli(argv: list[str]) -> dict:
    """Parse argv (argv[0]: props-coord or props-worker) with the real options; UsageError if wrong."""
    import typer.main

    prog, args = Path(argv[0]).name, list(argv[1:])
    if prog == "props-worker":
        from rollout_worker.cli import app

        return typer.main.get_command(app).make_context(prog, args).params
    if prog == "props-coord":
        from coordinator.cli import app

        group = typer.main.get_command(app)
        if args and args[0] in PENDING and args[0] not in group.commands:
            return vars(pending_parser(args[0]).parse_args(args[1:]))
        assert args and args[0] in group.commands, f"props-coord has no command {args[:1]} (has {sorted(group.commands)})"
        return group.commands[args[0]].make_context(args[0], args[1:]).params
    raise AssertionError(f"not a PROPS command: {argv}")


def check_command(argv: list[str], where: str) -> dict:
    try:
        params = parse_cli(argv)
    except Exception as e:
        pytest.fail(f"{where}: `{shlex.join(argv)}` does not parse: {e}")
    for arg in argv:
        if arg.startswith("deploy/"):
            assert (ROOT / arg).exists(), f"{where}: `{shlex.join(argv)}` names {arg}, which does not exist"
    return params


def command_lines(text: str) -> list[str]:
    """Shell lines (continuations joined) that run props-coord or props-worker, with comments dropped."""
    joined = re.sub(r"\\\n\s*(?://|#)?\s*", " ", text)  # a continuation, also inside a comment
    found = []
    for line in joined.splitlines():
        line = re.sub(r"^\s*(//|#)?\s*", "", line)
        if re.match(r"(props-coord|props-worker)\s", line) or " props-worker:" in line and line.startswith("docker run"):
            found.append(line.split(" #")[0].strip())
    return found


def image_args(argv: list[str]) -> list[str]:
    """`docker run [opts] IMAGE args...` -> ["props-worker", args...] (the image's entrypoint)."""
    i = next(i for i, a in enumerate(argv) if a.startswith("props-worker:"))
    return ["props-worker", *argv[i + 1:]]


FAKE_BIN = """#!{python}
import json, os, sys
with open(os.environ["ARGV_OUT"], "a") as f:
    f.write(json.dumps([os.path.basename(sys.argv[0]), *sys.argv[1:]]) + "\\n")
"""


@pytest.fixture
def fake_bin(tmp_path):
    """A directory of stand-ins for props-coord / props-worker that record their argv: (dir, read())."""
    bindir, out = tmp_path / "bin", tmp_path / "argv.jsonl"
    bindir.mkdir()
    for name in ("props-coord", "props-worker", "zenohd"):
        p = bindir / name
        p.write_text(FAKE_BIN.format(python=sys.executable))
        p.chmod(0o755)

    def calls() -> list[list[str]]:
        return [json.loads(x) for x in out.read_text().splitlines()] if out.exists() else []

    return bindir, out, calls


# ---- zenoh profiles ---------------------------------------------------------------------------------


def test_the_profiles_are_all_there():
    assert {p.name for p in PROFILES} == {
        "router.json5", "coordinator-client.json5", "worker.json5",
        "router-secure.json5", "coordinator-secure.json5", "worker-secure.json5", "observer-secure.json5", "operator-secure.json5",
    }


@pytest.mark.parametrize("path", PROFILES, ids=lambda p: p.name)
def test_profile_parses_with_multicast_off_and_loads_through_make_config(path):
    conf = as_dict(zenoh.Config.from_file(str(path)))
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["scouting"]["gossip"]["enabled"] is False
    mode = conf["mode"]
    assert mode == ("router" if path.name.startswith("router") else "client")
    endpoints = conf["listen"]["endpoints"] if mode == "router" else conf["connect"]["endpoints"]
    secure = "secure" in path.name
    assert endpoints and all(e.startswith("tls/" if secure else "tcp/") and e.endswith(":7447") for e in endpoints)
    tls = conf["transport"]["link"]["tls"]
    if secure:
        assert conf["transport"]["link"]["protocols"] == ["tls"]
        assert tls["enable_mtls"] is True
        paths = [v for k, v in tls.items() if k.endswith(("certificate", "private_key")) and v is not None]
        assert paths and all(Path(p).parent == Path("/etc/props/certs") and Path(p).name in CERT_FILES for p in paths)
        if mode == "client":
            assert tls["verify_name_on_connect"] is True
    else:
        assert all(v is None for k, v in tls.items() if k.endswith(("certificate", "private_key")))
    # How props-coord and props-worker load it: the file plus their overrides.
    loaded = as_dict(bus.make_config(mode, connect=["tcp/127.0.0.1:1"] if mode == "client" else None, config_file=path))
    assert loaded["scouting"]["multicast"]["enabled"] is False
    assert loaded["transport"]["link"]["tls"] == tls and loaded["access_control"] == conf["access_control"]


def check_acl(acl: dict, workers: list[str]) -> None:
    """A router's access control as make-secure.py writes it for worker CNs `workers`."""
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert all(r["permission"] == "allow" for r in rules.values())  # deny is the default, nothing to carve out
    assert {s: subjects[s]["cert_common_names"] for s in subjects} == {
        "coordinator": ["coordinator"], "observer": ["observer"], "operator": ["operator"], **{f"worker:{cn}": [cn] for cn in workers},
    }
    used = set()
    for p in acl["policies"]:
        assert set(p["subjects"]) <= set(subjects) and set(p["rules"]) <= set(rules), p
        used |= set(p["rules"])
    assert used == set(rules)
    by_subject: dict[str, set[str]] = {s: set() for s in subjects}
    for p in acl["policies"]:
        for s in p["subjects"]:
            by_subject[s] |= set(p["rules"])

    def granted(subject: str, flow: str, message: str) -> set[str]:
        return {k for r in by_subject[subject] if rules[r]["flows"] == [flow] and message in rules[r]["messages"]
                for k in rules[r]["key_exprs"]}

    # Only the coordinator may put on, or answer on, any key.
    assert {s for s in subjects if any(granted(s, "ingress", m) for m in ("put", "delete", "declare_queryable", "reply"))} == {"coordinator"}
    # Each worker asks for leases, submits and holds tokens on its own keys only (its CN, its processes').
    for cn in workers:
        mine = {f"props/*/{kind}/{cn}{tail}" for kind in ("lease", "submit") for tail in ("", "-p$*")}
        assert granted(f"worker:{cn}", "ingress", "query") == mine | {"props/*/policy", "props/*/status"}
        assert granted(f"worker:{cn}", "ingress", "liveliness_token") == {f"props/*/alive/worker/{cn}", f"props/*/alive/worker/{cn}-p$*"}
    # Nobody queries the unkeyed lease and submit keys (any id), and only the operator may stop a run.
    for s in subjects:
        asked = granted(s, "ingress", "query")
        assert not asked & {"props/*/lease", "props/*/submit", "props/*/lease/*", "props/*/submit/*", "props/*/**"}, s
        assert ("props/*/stop" in asked) == (s == "operator"), s
    history = {"props/*/progress/@adv/**", "props/*/events/@adv/**", "props/*/certificate/@adv/**"}  # what the coordinator kept
    assert granted("observer", "ingress", "query") == {"props/*/policy", "props/*/status"} | history


def test_router_secure_access_control_denies_by_default_and_binds_each_worker_id_to_its_certificate():
    acl = as_dict(zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router-secure.json5")))["access_control"]
    check_acl(acl, ["worker"])  # what deploy/ ships: the one worker identity make-certs.sh makes by default


def test_the_shipped_secure_files_are_what_make_secure_writes():
    r = subprocess.run([sys.executable, str(MAKE_SECURE), "--check"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr


def test_make_secure_writes_rules_and_deployments_for_n_workers(tmp_path):
    yaml = pytest.importorskip("yaml")
    r = subprocess.run([sys.executable, str(MAKE_SECURE), "--workers", "3", "--worker", "gpu_a", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    workers = ["worker-1", "worker-2", "worker-3", "gpu_a"]
    check_acl(as_dict(zenoh.Config.from_file(str(tmp_path / "zenoh" / "router-secure.json5")))["access_control"], workers)
    deployments = list(yaml.safe_load_all((tmp_path / "k8s" / "secure" / "workers.yaml").read_text()))
    assert [d["metadata"]["name"] for d in deployments] == ["props-worker-1", "props-worker-2", "props-worker-3", "props-worker-4"]
    for cn, d in zip(workers, deployments):
        spec = d["spec"]["template"]["spec"]
        assert d["spec"]["replicas"] == 1 and d["spec"]["strategy"] == {"type": "Recreate"}
        assert d["spec"]["selector"]["matchLabels"].items() <= d["spec"]["template"]["metadata"]["labels"].items()
        (certs,) = [v for v in spec["volumes"] if v["name"] == "certs"]
        assert certs["secret"]["items"] == [{"key": "ca.pem", "path": "ca.pem"}, {"key": f"{cn}.pem", "path": "worker.pem"},
                                            {"key": f"{cn}-key.pem", "path": "worker-key.pem"}]
        (c,) = spec["containers"]
        env = pod_env(c)
        params = check_command(["props-worker", *[re.sub(r"\$\((\w+)\)", lambda m: env[m.group(1)], a) for a in c["args"]]], d["metadata"]["name"])
        assert params["worker_id"] == cn and params["connect"] == ["tls/props-router:7447"]
        assert env["PROPS_ZENOH_CONFIG"] == "/etc/props/zenoh/worker-secure.json5"


@pytest.mark.parametrize("args, why", [
    (["--worker", "coordinator"], "reserved"), (["--worker", "operator"], "reserved"), (["--worker", "a.b"], "worker CN 'a.b'"),
    (["--worker", "w", "--worker", "w-p1"], "would be its"), (["--worker", "w", "--worker", "w"], "given twice"),
    (["--workers", "0"], "at least 1"),
])
def test_make_secure_refuses_identities_that_cannot_be_bound(tmp_path, args, why):
    r = subprocess.run([sys.executable, str(MAKE_SECURE), *args, "--out", str(tmp_path)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and why in r.stderr, r.stderr
    assert not (tmp_path / "zenoh").exists()


@pytest.mark.timeout(20)
def test_plain_router_profile_routes_the_plain_client_profiles():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(conf) as router:
        coord_conf = bus.make_config("client", connect=[endpoint], config_file=DEPLOY / "zenoh" / "coordinator-client.json5")
        worker_conf = bus.make_config("client", connect=[endpoint], config_file=DEPLOY / "zenoh" / "worker.json5")
        with zenoh.open(coord_conf) as coord, zenoh.open(worker_conf) as worker:

            def on_lease(query):
                with query:
                    query.reply("props/plain/lease", b"lease")

            queryable = coord.declare_queryable("props/plain/lease", on_lease, complete=True)
            token = worker.liveliness().declare_token("props/plain/alive/worker/w1")
            end = time.monotonic() + 5
            got = None
            while time.monotonic() < end and got is None:
                got = bus.request(worker, "props/plain/lease", b"", timeout=0.5)
            assert got == (True, b"lease")
            alive = [str(r.ok.key_expr) for r in router.liveliness().get("props/**", timeout=1) if r.ok is not None]
            assert alive == ["props/plain/alive/worker/w1"]
            token.undeclare()
            queryable.undeclare()


# ---- make-certs.sh ---------------------------------------------------------------------------------------


def run_make_certs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(MAKE_CERTS), *args], capture_output=True, text=True, timeout=30)


def test_make_certs_makes_a_ca_a_router_and_client_identities(tmp_path):
    out = tmp_path / "certs"
    r = run_make_certs("--host", "router.lab.example", "--host", "10.0.0.5", "--observer", "--operator", out.as_posix())
    assert r.returncode == 0, r.stderr
    assert {p.name for p in out.iterdir()} == CERT_FILES | {"ca-key.pem"}
    for name in ("router", "coordinator", "worker", "observer", "operator"):
        subprocess.run(["openssl", "verify", "-CAfile", out / "ca.pem", out / f"{name}.pem"], check=True, capture_output=True)
        subject = subprocess.run(["openssl", "x509", "-in", out / f"{name}.pem", "-noout", "-subject", "-ext", "extendedKeyUsage"],
                                 check=True, capture_output=True, text=True).stdout
        assert f"CN = {'props-router' if name == 'router' else name}" in subject
        assert ("TLS Web Server Authentication" if name == "router" else "TLS Web Client Authentication") in subject
        assert stat.S_IMODE((out / f"{name}-key.pem").stat().st_mode) == 0o600
    san = subprocess.run(["openssl", "x509", "-in", out / "router.pem", "-noout", "-ext", "subjectAltName"],
                         check=True, capture_output=True, text=True).stdout
    for name in ("DNS:localhost", "IP Address:127.0.0.1", "DNS:props-router", "DNS:router.lab.example", "IP Address:10.0.0.5"):
        assert name in san
    # A second identity from the same CA, later: the CA key is not copied next to it.
    more = tmp_path / "more"
    r = run_make_certs("--ca-dir", out.as_posix(), "--worker", "worker-gpu", more.as_posix())
    assert r.returncode == 0, r.stderr
    assert (more / "worker-gpu.pem").is_file() and not (more / "ca-key.pem").exists()
    subprocess.run(["openssl", "verify", "-CAfile", out / "ca.pem", more / "worker-gpu.pem"], check=True, capture_output=True)
    assert "python deploy/make-secure.py --worker worker-gpu --out DIR" in r.stdout  # the router must name it


def test_make_certs_makes_one_certificate_per_worker_host_named_by_its_worker_id(tmp_path):
    from protocol.identity import common_name

    out = tmp_path / "certs"
    r = run_make_certs("--workers", "3", out.as_posix())
    assert r.returncode == 0, r.stderr
    made = {p.name for p in out.iterdir()}
    assert {f"worker-{i}{tail}.pem" for i in (1, 2, 3) for tail in ("", "-key")} <= made and "worker.pem" not in made
    for i in (1, 2, 3):  # the CN, read as the worker reads it (its default id)
        assert common_name((out / f"worker-{i}.pem").read_bytes()) == f"worker-{i}"
    assert "python deploy/make-secure.py --workers 3 --out DIR" in r.stdout


def test_make_certs_refuses_what_it_cannot_do(tmp_path):
    assert run_make_certs("--help").returncode == 0
    assert run_make_certs().returncode == 2
    assert run_make_certs("--bogus", str(tmp_path / "a")).returncode == 2
    bad = run_make_certs("--worker", "coordinator", str(tmp_path / "b"))
    assert bad.returncode == 2 and "reserved" in bad.stderr
    assert run_make_certs("--worker", "a.b", str(tmp_path / "b")).returncode == 2  # a CN is a worker id
    assert run_make_certs("--workers", "0", str(tmp_path / "b")).returncode == 2
    assert run_make_certs(str(tmp_path / "c")).returncode == 0
    again = run_make_certs(str(tmp_path / "c"))  # never overwrites keys by surprise
    assert again.returncode == 1 and "--force" in again.stderr


def test_no_private_key_or_certificate_is_committed():
    tracked = subprocess.run(["git", "ls-files", "deploy"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    assert not [f for f in tracked if f.endswith((".pem", ".key", ".crt"))]


# ---- systemd ---------------------------------------------------------------------------------------------

UNITS = DEPLOY / "systemd"


def systemd_verify(paths: list[Path]) -> list[str]:
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, paths)], capture_output=True, text=True, timeout=60)
    return [line for line in (r.stdout + r.stderr).splitlines() if line.strip()]


def test_systemd_units_pass_systemd_analyze_verify(tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    # A template is verified as an instance: props-worker@4.service (4 simulation processes).
    worker = tmp_path / "props-worker@4.service"
    shutil.copy(UNITS / "props-worker@.service", worker)
    broken = tmp_path / "broken@4.service"
    broken.write_text(worker.read_text().replace("Restart=always", "Restart=sometimes\nBogusKey=1"))
    complaints = systemd_verify([broken])
    if not any("BogusKey" in c for c in complaints):
        pytest.skip(f"systemd-analyze verify does not report unit errors here: {complaints}")
    # The binaries are not installed on this machine; that one complaint is expected.
    missing = re.compile(r"Command /usr/local/bin/(props-coord|props-worker|zenohd) is not executable")
    lines = systemd_verify([UNITS / "props-coordinator.service", worker, UNITS / "props-router.service"])
    assert [line for line in lines if not missing.search(line)] == []


def env_file(path: Path) -> dict[str, str]:
    env = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, _, value = line.partition("=")
            env[key.strip()] = value.strip()
    return env


def exec_start(unit: Path) -> str:
    text = re.sub(r"\\\n", " ", unit.read_text())
    (line,) = [x for x in text.splitlines() if x.startswith("ExecStart=")]
    return line[len("ExecStart="):]


def systemd_expand(command: str, env: dict[str, str], instance: str) -> list[str]:
    """systemd's rules: %i, ${VAR} as one word, $VAR split on whitespace, $$ a literal $."""
    argv = []
    for word in shlex.split(command.replace("%i", instance)):
        m = re.fullmatch(r"\$(\w+)", word)
        if m:
            argv.extend(env.get(m.group(1), "").split())
            continue
        argv.append(re.sub(r"\$\{(\w+)\}", lambda v: env.get(v.group(1), ""), word.replace("$$", "\0")).replace("\0", "$"))
    return argv


def test_worker_unit_runs_props_worker_with_valid_options():
    argv = systemd_expand(exec_start(UNITS / "props-worker@.service"), env_file(UNITS / "worker.env"), instance="4")
    assert argv[0] == "/usr/local/bin/props-worker"
    params = check_command(argv, "props-worker@.service")
    assert params["procs"] == 4 and params["connect"] == [env_file(UNITS / "worker.env")["PROPS_ROUTER"]]


def test_router_unit_runs_props_coord_router_or_zenohd_with_the_profile(tmp_path, fake_bin):
    """props-router.service: `props-coord router` (no zenohd needed) by default, zenohd when router.env says so."""
    bindir, out, calls = fake_bin
    argv = systemd_expand(exec_start(UNITS / "props-router.service"), {}, instance="")
    assert argv[:2] == ["/bin/sh", "-c"]
    script = argv[2].replace("/usr/local/bin/", f"{bindir}/")
    env = {**os.environ, **env_file(UNITS / "router.env"), "ARGV_OUT": str(out)}
    assert env["PROPS_ROUTER_IMPL"] == "props-coord"
    subprocess.run(["sh", "-c", script], env=env, check=True, timeout=20)
    subprocess.run(["sh", "-c", script], env={**env, "PROPS_ROUTER_CONFIG": "/etc/props/zenoh/router-secure.json5"}, check=True, timeout=20)
    subprocess.run(["sh", "-c", script], env={**env, "PROPS_ROUTER_IMPL": "zenohd"}, check=True, timeout=20)
    plain, secure, zenohd = calls()
    assert check_command(plain, "props-router.service")["zenoh_config"] == "/etc/props/zenoh/router.json5"
    assert plain[:2] == ["props-coord", "router"]
    assert check_command(secure, "props-router.service (secure)")["zenoh_config"] == "/etc/props/zenoh/router-secure.json5"
    assert zenohd == ["zenohd", "--config", "/etc/props/zenoh/router.json5"]
    assert Path(env["PROPS_ROUTER_CONFIG"]).name in {p.name for p in PROFILES}


def test_coordinator_unit_starts_a_run_then_resumes_it(tmp_path, fake_bin):
    bindir, out, calls = fake_bin
    argv = systemd_expand(exec_start(UNITS / "props-coordinator.service"), {}, instance="")
    assert argv[:2] == ["/bin/sh", "-c"]
    script = argv[2].replace("/usr/local/bin/", f"{bindir}/")
    env = {**os.environ, **env_file(UNITS / "coordinator.env"), "PROPS_RUN_DIR": str(tmp_path / "run"), "ARGV_OUT": str(out)}
    subprocess.run(["sh", "-c", script], env=env, check=True, timeout=20)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / checkpoint.CHECKPOINT).write_bytes(b"")
    subprocess.run(["sh", "-c", script], env=env, check=True, timeout=20)
    (tmp_path / "run" / checkpoint.CHECKPOINT).unlink()
    (tmp_path / "run" / checkpoint.OLD_CHECKPOINT).write_bytes(b"")
    subprocess.run(["sh", "-c", script], env=env, check=True, timeout=20)
    first, second, old = calls()
    fresh = check_command(first, "props-coordinator.service (new run)")
    assert fresh["run_dir"] == str(tmp_path / "run") and fresh["local_workers"] == 0 and fresh["task"] == "car"
    resumed = check_command(second, "props-coordinator.service (restart)")
    assert resumed["resume"] == tmp_path / "run" and resumed["task"] is None  # a resumed run keeps its settings
    # An older version's checkpoint goes to --resume too, which refuses it (exit 65, not restarted):
    # a new run must not overwrite it.
    assert check_command(old, "props-coordinator.service (older checkpoint)")["resume"] == tmp_path / "run"


def test_checkpoint_file_name_used_by_units_and_manifests_is_the_coordinators():
    assert (checkpoint.CHECKPOINT, checkpoint.OLD_CHECKPOINT) == ("checkpoint.json", "checkpoint.pkl")
    (c,) = base_objects()[("Job", "props-coordinator")]["spec"]["template"]["spec"]["containers"]
    for where, text in (("props-coordinator.service", exec_start(UNITS / "props-coordinator.service")), ("k8s Job", c["args"][0])):
        assert f"/{checkpoint.CHECKPOINT}" in text and f"/{checkpoint.OLD_CHECKPOINT}" in text, where


def unit_setting(unit: Path, key: str) -> list[str]:
    return [line.split("=", 1)[1] for line in unit.read_text().splitlines() if line.startswith(f"{key}=")]


# The exit statuses of props-coord that restarting cannot change (docs/run-directory.md): a refused
# setting or a finished run (2), a checkpoint refused (65). A crash (1) and a full disk (75) are retried.
NOT_RETRIED = {2, checkpoint.EXIT_DATAERR}
RETRIED = {1, checkpoint.EXIT_TEMPFAIL}


def test_coordinator_unit_does_not_restart_loop_on_a_data_or_configuration_error():
    unit = UNITS / "props-coordinator.service"
    assert unit_setting(unit, "Restart") == ["on-failure"]
    (prevent,) = unit_setting(unit, "RestartPreventExitStatus")
    assert {int(x) for x in prevent.split()} == NOT_RETRIED and not RETRIED & {int(x) for x in prevent.split()}
    assert NOT_RETRIED == {2, 65} and RETRIED == {1, 75}


def test_coordinator_job_fails_at_once_on_a_data_or_configuration_error():
    job = base_objects()[("Job", "props-coordinator")]["spec"]
    assert job["template"]["spec"]["restartPolicy"] == "Never"  # what a podFailurePolicy requires
    assert job["backoffLimit"] >= 1  # crashes and a full disk are retried
    rules = job["podFailurePolicy"]["rules"]
    fail = [r for r in rules if r["action"] == "FailJob"]
    assert len(fail) == 1 and fail[0]["onExitCodes"]["operator"] == "In"
    assert fail[0]["onExitCodes"]["containerName"] == "coordinator"
    assert set(fail[0]["onExitCodes"]["values"]) == NOT_RETRIED
    assert {"action": "Ignore", "onPodConditions": [{"type": "DisruptionTarget"}]} in rules
    assert all(r["action"] in ("FailJob", "Ignore", "Count", "FailIndex") for r in rules)
    (c,) = job["template"]["spec"]["containers"]
    assert c["name"] == "coordinator"


# ---- container --------------------------------------------------------------------------------------------


def containerfile() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", (DEPLOY / "container" / "Containerfile").read_text())
    return [tuple(line.split(None, 1)) for line in text.splitlines() if line.strip() and not line.startswith("#")]


def test_containerfile_builds_the_worker_from_this_repository():
    instructions = containerfile()
    assert instructions[0] == ("FROM", "python:3.11-slim")
    for op, arg in instructions:
        if op == "COPY":
            *sources, _ = arg.split()
            for src in sources:
                assert (ROOT / src).exists(), f"COPY {src}: not in the build context (the repository root)"
    run = " ".join(arg for op, arg in instructions if op == "RUN")
    assert "pip install --extra-index-url https://download.pytorch.org/whl/cpu ." in run
    entrypoint = json.loads(dict(instructions)["ENTRYPOINT"])
    cmd = json.loads(dict(instructions)["CMD"])
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert entrypoint == ["props-worker"] and "props-worker" in scripts
    check_command(entrypoint + cmd, "Containerfile ENTRYPOINT + CMD")
    assert dict(instructions)["USER"].split(":")[0] != "0"


# ---- Kubernetes ---------------------------------------------------------------------------------------------

K8S = DEPLOY / "k8s"


def manifests() -> dict[str, list[dict]]:
    yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read the manifests (add pyyaml to the test extras)")
    docs = {}
    for path in sorted(K8S.rglob("*.yaml")):
        docs[str(path.relative_to(K8S))] = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
    return docs


def base_objects() -> dict[tuple[str, str], dict]:
    objs = {}
    for name, docs in manifests().items():
        if name.startswith("base/") and not name.endswith("kustomization.yaml"):
            for d in docs:
                objs[(d["kind"], d["metadata"]["name"])] = d
    return objs


def test_every_manifest_is_well_formed():
    docs = manifests()
    assert docs
    for name, objs in docs.items():
        assert objs, f"{name} is empty"
        for d in objs:
            assert isinstance(d.get("apiVersion"), str) and isinstance(d.get("kind"), str), name
            if d["kind"] not in ("Kustomization", "Component"):
                assert re.fullmatch(r"[a-z0-9]([-a-z0-9]*[a-z0-9])?", d["metadata"]["name"]), name
    kinds = {k for k, _ in base_objects()}
    assert {"Deployment", "Service", "Job", "ConfigMap", "PersistentVolumeClaim", "HorizontalPodAutoscaler"} <= kinds
    assert [d["kind"] for d in docs["certs-secret.yaml"]] == ["Secret"]


def test_manifests_are_consistent():
    objs = base_objects()
    zenoh_files = set(objs[("ConfigMap", "props-zenoh")]["data"])
    pods = {name: d["spec"]["template"] for (kind, name), d in objs.items() if kind in ("Deployment", "Job")}
    assert set(pods) == {"props-router", "props-coordinator", "props-worker"}
    for (kind, name), d in objs.items():
        if kind == "Deployment":
            assert d["spec"]["selector"]["matchLabels"].items() <= d["spec"]["template"]["metadata"]["labels"].items(), name
    for name, pod in pods.items():
        volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
        for c in pod["spec"]["containers"]:
            for m in c.get("volumeMounts", []):
                assert m["name"] in volumes, f"{name}: mount of undeclared volume {m['name']}"
            words = " ".join(c.get("args", []) + [e.get("value", "") for e in c.get("env", [])])
            for f in re.findall(r"/etc/props/zenoh/([\w.-]+)", words):
                assert f in zenoh_files, f"{name} uses /etc/props/zenoh/{f}, not in the ConfigMap props-zenoh"
        for v in volumes.values():
            if "configMap" in v:
                assert v["configMap"]["name"] == "props-zenoh"
            if "persistentVolumeClaim" in v:
                assert ("PersistentVolumeClaim", v["persistentVolumeClaim"]["claimName"]) in objs
    service = objs[("Service", "props-router")]
    router = pods["props-router"]
    assert service["spec"]["selector"].items() <= router["metadata"]["labels"].items()
    ports = {p["name"]: p["containerPort"] for p in router["spec"]["containers"][0]["ports"]}
    assert [(p["port"], ports[p["targetPort"]]) for p in service["spec"]["ports"]] == [(7447, 7447)]
    hpa = objs[("HorizontalPodAutoscaler", "props-worker")]
    assert (hpa["spec"]["scaleTargetRef"]["kind"], hpa["spec"]["scaleTargetRef"]["name"]) == ("Deployment", "props-worker")


def test_configmap_holds_the_profiles_byte_for_byte():
    r = subprocess.run([sys.executable, str(K8S / "make-configmap.py"), "--check"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    data = base_objects()[("ConfigMap", "props-zenoh")]["data"]
    assert data == {p.name: p.read_text() for p in PROFILES}


def test_secure_overlay_mounts_each_pod_only_its_own_key():
    docs = [d for name, ds in manifests().items() if name.startswith("secure/") for d in ds if d["kind"] != "Kustomization"]
    pods = {d["metadata"]["name"]: d for d in docs if "$patch" not in d}
    # The router, the coordinator, and one Deployment per worker identity (the shipped one: CN "worker").
    own = {"props-router": "router", "props-coordinator": "coordinator", "props-worker-1": "worker"}
    assert set(pods) == set(own)
    for name, identity in own.items():
        spec = pods[name]["spec"]["template"]["spec"]
        (certs,) = [v for v in spec["volumes"] if v["name"] == "certs"]
        assert {(i["key"], i["path"]) for i in certs["secret"]["items"]} == {
            ("ca.pem", "ca.pem"), (f"{identity}.pem", f"{identity}.pem"), (f"{identity}-key.pem", f"{identity}-key.pem")}
        (c,) = spec["containers"]
        words = " ".join(c.get("args", []) + [e["value"] for e in c.get("env", [])])
        assert f"{'router' if identity == 'router' else identity}-secure.json5" in words
        if identity != "router":
            assert "tls/props-router:7447" in words
    # The base's shared worker Deployment and its autoscaler are not in the secure profile.
    assert {(d["kind"], d["metadata"]["name"]) for d in docs if d.get("$patch") == "delete"} == {
        ("Deployment", "props-worker"), ("HorizontalPodAutoscaler", "props-worker")}


def pod_env(container: dict) -> dict[str, str]:
    return {e["name"]: e["value"] for e in container.get("env", [])}


def test_worker_deployment_runs_props_worker_with_valid_options():
    (c,) = base_objects()[("Deployment", "props-worker")]["spec"]["template"]["spec"]["containers"]
    env = pod_env(c)
    args = [re.sub(r"\$\((\w+)\)", lambda m: env[m.group(1)], a) for a in c["args"]]  # Kubernetes' $(VAR)
    params = check_command(["props-worker", *args], "k8s worker Deployment")  # the image's entrypoint
    assert params["connect"] == ["tcp/props-router:7447"] and params["procs"] == 1


def test_coordinator_job_starts_a_run_then_resumes_it(tmp_path, fake_bin):
    bindir, out, calls = fake_bin
    (c,) = base_objects()[("Job", "props-coordinator")]["spec"]["template"]["spec"]["containers"]
    assert c["command"] == ["/bin/sh", "-c"]
    env = {**os.environ, **pod_env(c), "PROPS_RUN_DIR": str(tmp_path / "run"), "ARGV_OUT": str(out),
           "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"}
    subprocess.run(["sh", "-c", c["args"][0]], env=env, check=True, timeout=20)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / checkpoint.CHECKPOINT).write_bytes(b"")
    subprocess.run(["sh", "-c", c["args"][0]], env=env, check=True, timeout=20)
    first, second = calls()
    fresh = check_command(first, "k8s coordinator Job (new run)")
    assert fresh["connect"] == ["tcp/props-router:7447"] and fresh["local_workers"] == 0 and fresh["display"] is False
    resumed = check_command(second, "k8s coordinator Job (restart)")
    assert resumed["resume"] == tmp_path / "run"


def kustomize(path: Path) -> dict[tuple[str, str], dict]:
    if shutil.which("kubectl") is None:
        pytest.skip("kubectl is not installed")
    r = subprocess.run(["kubectl", "kustomize", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    yaml = pytest.importorskip("yaml")
    return {(d["kind"], d["metadata"]["name"]): d for d in yaml.safe_load_all(r.stdout)}


@pytest.mark.parametrize("overlay", ["base", "secure"])
def test_kustomize_renders_the_overlay(overlay):
    objs = kustomize(K8S / overlay)
    name = "props-worker-1" if overlay == "secure" else "props-worker"
    (worker,) = objs[("Deployment", name)]["spec"]["template"]["spec"]["containers"]
    assert pod_env(worker)["PROPS_ROUTER"] == ("tls" if overlay == "secure" else "tcp") + "/props-router:7447"
    assert worker["image"] == "props-worker:0.1.0"
    assert {c["image"] for d in objs.values() if d["kind"] in ("Deployment", "Job")
            for c in d["spec"]["template"]["spec"]["containers"] if c["name"] != "router"} == {"props-worker:0.1.0"}
    workers = {n for kind, n in objs if kind == "Deployment" and n.startswith("props-worker")}
    assert workers == {name}
    assert (("HorizontalPodAutoscaler", "props-worker") in objs) == (overlay == "base")
    (router,) = objs[("Deployment", "props-router")]["spec"]["template"]["spec"]["containers"]
    assert router["image"].startswith("eclipse/zenoh:") and router["args"] == ["-c", "$(PROPS_ROUTER_CONFIG)"]
    assert pod_env(router)["PROPS_ROUTER_CONFIG"] == f"/etc/props/zenoh/router{'-secure' if overlay == 'secure' else ''}.json5"


@pytest.mark.parametrize("overlay", ["base", "secure"])
def test_the_python_router_component_runs_props_coord_router_with_the_overlays_profile(overlay, tmp_path):
    """Without the zenohd image: the components lines of base/kustomization.yaml uncommented run
    props-coord router in the project's image, with the overlay's profile."""
    k8s = tmp_path / "k8s"
    shutil.copytree(K8S, k8s)
    base = k8s / "base" / "kustomization.yaml"
    text = base.read_text()
    commented = "# components:\n#   - ../python-router\n"
    assert commented in text
    base.write_text(text.replace(commented, "components:\n  - ../python-router\n"))
    objs = kustomize(k8s / overlay)
    spec = objs[("Deployment", "props-router")]["spec"]["template"]["spec"]
    (router,) = spec["containers"]
    assert router["image"] == "props-worker:0.1.0" and router["command"] == ["props-coord"]
    env = pod_env(router)
    argv = ["props-coord", *[re.sub(r"\$\((\w+)\)", lambda m: env[m.group(1)], a) for a in router["args"]]]
    params = check_command(argv, f"k8s python router ({overlay})")
    assert params["zenoh_config"] == f"/etc/props/zenoh/router{'-secure' if overlay == 'secure' else ''}.json5"
    assert {m["mountPath"] for m in router["volumeMounts"]} >= {"/etc/props/zenoh", "/tmp"} | ({"/etc/props/certs"} if overlay == "secure" else set())
    assert spec["securityContext"]["runAsUser"] == 10001  # the image's user
    assert [p["containerPort"] for p in router["ports"]] == [7447]


# ---- every command line written in deploy/ -----------------------------------------------------------------


def documented_commands() -> list[tuple[str, list[str]]]:
    sources = [DEPLOY / "README.md", DEPLOY / "container" / "README.md", DEPLOY / "container" / "Containerfile",
               *PROFILES, *sorted(K8S.rglob("*.yaml"))]
    found = []
    for path in sources:
        for line in command_lines(path.read_text()):
            argv = shlex.split(line)
            found.append((f"{path.relative_to(ROOT)}: {line}", image_args(argv) if argv[0] == "docker" else argv))
    return found


def test_every_documented_command_line_parses_with_the_real_cli():
    commands = documented_commands()
    names = {argv[0] for _, argv in commands}
    assert names == {"props-coord", "props-worker"} and len(commands) >= 15
    for where, argv in commands:
        check_command(argv, where)


def test_readme_walkthrough_covers_each_profile_with_the_matching_endpoint():
    commands = [argv for where, argv in documented_commands() if where.startswith("deploy/README.md")]
    for argv in commands:
        params = parse_cli(argv)
        config = params.get("zenoh_config") or ""
        endpoints = (params.get("connect") or []) + (params.get("listen") or [])
        if config:
            assert all(e.startswith("tls/" if "secure" in config else "tcp/") for e in endpoints), argv
    configs = {Path(parse_cli(a).get("zenoh_config") or "-").name for a in commands}
    assert {"coordinator-client.json5", "worker.json5", "coordinator-secure.json5", "worker-secure.json5",
            "router-secure.json5"} <= configs
