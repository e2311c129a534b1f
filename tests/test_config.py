"""RunConfig from its sources (defaults, a TOML file, the command line, a resumed run): the traps a
new user fell into are refused by name, and a resumed run keeps the settings that decide its result."""
from __future__ import annotations

import pytest

from coordinator.config import ConfigError, RunConfig, load_toml, read_saved_config
from coordinator.leases import LeasePolicy


def toml(tmp_path, text: str) -> dict:
    path = tmp_path / "run.toml"
    path.write_text(text)
    return load_toml(path)


@pytest.mark.parametrize(
    "text, needles",
    [
        ('[lease]\ntarget_s = "fast"\n', ["lease.target_s", "'fast'"]),
        ("lease = 5\n", ["lease", "5"]),
        ('delta = "0.05"\n', ["delta", "'0.05'"]),
        ("M = 30.5\n", ["M", "30.5"]),
        ("M = true\n", ["M", "True"]),
        ('listen = "tcp/127.0.0.1:7447"\n', ["listen"]),
        ("[lease]\ntarget_s = -1.0\n", ["target_s"]),
        ("[lease]\nfirst_sise = 4\n", ["first_sise", "first_size"]),
        ('[task_params]\nhorizonn = 6.0\n', ["task_params", "horizonn"]),
        ('[task_params]\nhorizon = "long"\n', ["task_params", "horizon"]),
        ("[algorithm_config]\nL = 5\n", ["algorithm_config.L", "5", "L = 20", "-L"]),
        ("[algorithm_config]\ndelta = 0.1\n", ["algorithm_config.delta", "0.05", "--delta"]),
        ("checkpoint_seconds = -1.0\n", ["checkpoint_seconds", "-1.0", "0: after every iteration"]),
        ("checkpoint_seconds = nan\n", ["checkpoint_seconds", "nan"]),
    ],
)
def test_a_bad_setting_in_a_file_is_refused_naming_it(tmp_path, text, needles):
    with pytest.raises(ConfigError) as e:
        RunConfig.from_sources({}, toml=toml(tmp_path, text), toml_path=tmp_path / "run.toml")
    message = str(e.value)
    for needle in needles:
        assert needle in message, (needle, message)
    assert "not supported between" not in message and "unexpected keyword" not in message


def test_a_fresh_run_takes_defaults_then_the_file_then_the_command_line(tmp_path):
    values = toml(tmp_path, 'task = "quadratic"\nM = 40\nseed = 3\n[lease]\ntarget_s = 0.5\n[task_params]\n')
    cfg, notes = RunConfig.from_sources({"M": 50, "seed": None, "listen": ("tcp/127.0.0.1:9000",)}, toml=values)
    assert (cfg.task, cfg.M, cfg.seed, cfg.L, cfg.listen) == ("quadratic", 50, 3, 20, ("tcp/127.0.0.1:9000",))
    assert cfg.lease == LeasePolicy(target_s=0.5) and notes == []


def saved_run(tmp_path, **kw) -> dict:
    """The config.json a run of these settings leaves in its directory, read back as --resume reads it."""
    from coordinator import checkpoint as ckpt

    run_dir = tmp_path / "r"
    ckpt.write_json(run_dir / ckpt.CONFIG, {"config": RunConfig(task="quadratic", M=40, run_dir=str(run_dir), **kw).to_dict()})
    return read_saved_config(run_dir)


def test_resume_refuses_a_result_setting_that_differs_naming_the_option_as_typed(tmp_path):
    saved = saved_run(tmp_path)
    with pytest.raises(ConfigError) as e:
        RunConfig.from_sources({"M": 100}, resumed=saved, resume_dir=tmp_path / "r")
    assert "-M 100" in str(e.value) and "M = 40" in str(e.value) and "--M" not in str(e.value)


def test_resume_with_a_config_file_checks_the_file_too(tmp_path):
    saved = saved_run(tmp_path)
    path = tmp_path / "run.toml"
    with pytest.raises(ConfigError) as e:
        RunConfig.from_sources({}, toml=toml(tmp_path, "seed = 9\n"), toml_path=path, resumed=saved, resume_dir=tmp_path / "r")
    assert str(path) in str(e.value) and "'seed'" in str(e.value) and "seed = 0" in str(e.value)
    # The file's settings of where the run goes are taken, and said; the same result setting is noted as ignored.
    cfg, notes = RunConfig.from_sources(
        {}, toml=toml(tmp_path, 'M = 40\nlocal_workers = 1\nmax_iterations = 300\n'), toml_path=path, resumed=saved,
        resume_dir=tmp_path / "r",
    )
    assert (cfg.M, cfg.local_workers, cfg.max_iterations, cfg.run_dir) == (40, 1, 300, str(tmp_path / "r"))
    assert any("'M'" in n and "ignored" in n for n in notes)
    assert any(n.startswith("local_workers: -1 -> 1") for n in notes)
    assert any(n.startswith("max_iterations: 200 -> 300") for n in notes)


def test_resume_of_a_directory_without_a_run_says_so(tmp_path):
    with pytest.raises(ConfigError, match="no such directory"):
        read_saved_config(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no config.json"):
        read_saved_config(tmp_path / "empty")


def test_resolved_draws_the_run_id_once_and_keeps_it():
    cfg = RunConfig(task="quadratic").resolved()
    assert cfg.resolved() == cfg and cfg.run_dir.endswith(cfg.run_id)


def test_the_saved_config_round_trips(tmp_path):
    cfg = RunConfig(task="quadratic", M=40, listen=("tcp/127.0.0.1:1",), lease=LeasePolicy(first_size=2), task_params={"noise": 0.2})
    assert RunConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("option, endpoint, needle", [
    ("--listen", "garbage", "'garbage' is not a Zenoh endpoint: write <protocol>/<host>:<port>"),
    ("--listen", "tcp/127.0.0.1", "a tcp endpoint needs a host and a port"),
    ("--connect", "tcp/10.0.0.5:99999", "port in [0, 65535]"),
])
def test_a_malformed_endpoint_is_refused_naming_the_option_and_the_form(option, endpoint, needle):
    from coordinator.config import check_endpoints

    with pytest.raises(ConfigError) as e:
        check_endpoints(option, [endpoint])
    assert str(e.value).startswith(option) and needle in str(e.value)
    for good in ("tcp/127.0.0.1:7447", "tls/[::1]:7447", "tcp/router.example:7447?iface=eth0", "unixsock-stream//tmp/z.sock"):
        check_endpoints(option, [good])


def test_ranges_are_refused_before_the_task_is_loaded():
    import subprocess
    import sys

    probe = ("import sys\nfrom coordinator.config import ConfigError, RunConfig\n"
             "try:\n    RunConfig(task='car', M=0)\nexcept ConfigError as e:\n    print(e)\n"
             "print(sorted(m for m in sys.modules if m.startswith(('numba', 'scipy', 'rollout_worker.tasks.car'))))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60).stdout.splitlines()
    assert out == ["setting 'M': must be an integer in [2, 100000] (the protocol's MAX_SAMPLES), got 0", "[]"], out
