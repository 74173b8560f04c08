"""Service settings files: wrong types and bad instance ids are refused naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.local import endpoint, free_port
from service.model import load_backend
from service.server import Service, main
from service.settings import ServiceConfig, load_settings, settings_from_dict


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        ({"idle_timeout_s": "10"}, "idle_timeout_s"),
        ({"workers": 2.5}, "workers"),
        ({"allow_untrained_fallback": 1}, "allow_untrained_fallback"),
        ({"model": 3}, "model"),
        ({"limits": {"max_objects": "5"}}, "limits.max_objects"),
        ({"limits": {"max_plan_time_s": None}}, "limits.max_plan_time_s"),
        ({"listen": "tcp/127.0.0.1:7447"}, "listen"),
        ({"state_dir": 5}, "state_dir"),
        ({"state_dir": None}, "state_dir"),
        ({"model": None}, "model"),
        ({"instance_id": "*"}, "instance_id"),
        ({"instance_id": "a/b"}, "instance_id"),
        ({"instance_id": ""}, "instance_id"),
        ({"checkpoint_every": -1}, "checkpoint_every"),
        ({"checkpoint_every": 2.5}, "checkpoint_every"),
    ],
)
def test_bad_settings_raise_value_error_naming_the_field(raw: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"^{field}:"):
        settings_from_dict(raw)


def test_good_settings_load(tmp_path: Path) -> None:
    f = tmp_path / "s.json"
    good = {
        "idle_timeout_s": 10,
        "limits": {"max_plan_time_s": 5},
        "instance_id": "cell-3_a",
        "listen": ["tcp/127.0.0.1:7447"],
        "zenoh_config": None,
        "mode": None,
    }
    f.write_text(json.dumps(good))
    cfg = load_settings(f)
    assert isinstance(cfg, ServiceConfig) and cfg.idle_timeout_s == 10
    assert cfg.limits.max_plan_time_s == 5 and cfg.instance_id == "cell-3_a"


def test_service_check_exits_2_on_a_bad_instance_id(capsys: pytest.CaptureFixture) -> None:
    assert main(["--check", "--instance-id", "*", "--model", "untrained"]) == 2


def test_a_model_name_that_does_not_load_is_an_error_not_an_untrained_model(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Only the shipped names may fall back to an untrained model; a typo fails, in the
    loader, in ``--check`` (which now loads the model) and at start."""
    with pytest.raises(ValueError, match="model: cannot load 'default-mixd'"):
        load_backend("default-mixd")
    assert main(["--check", "--model", "default-mixd"]) == 2
    assert "cannot load 'default-mixd'" in caplog.text
    state = ["--state-dir", str(tmp_path / "s"), "--listen", endpoint(free_port())]
    assert main(["--model", "default-mixd", *state]) == 2
    assert load_backend("untrained:fixed").trained is False  # asked for by name: allowed


def test_check_reports_the_model_it_would_serve(capsys: pytest.CaptureFixture) -> None:
    assert main(["--check", "--model", "untrained:fixed"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model_loaded"] == {"name": "untrained:fixed", "trained": False}


def test_a_taken_listen_port_is_a_one_line_error(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_port()
    first = ServiceConfig(state_dir=tmp_path / "a", model="untrained", listen=(endpoint(port),))
    with Service(first, load_backend("untrained")):
        args = ["--model", "untrained", "--state-dir", str(tmp_path / "b")]
        assert main([*args, "--listen", endpoint(port)]) == 2
    assert "cannot open the Zenoh session" in caplog.text and str(port) in caplog.text


def test_main_puts_its_signal_handlers_back(tmp_path: Path) -> None:
    """A main that returned (here: a model that does not load) left SIGTERM set to a dead
    event, and forked children (a multiprocessing pool) inherited it and could not be
    terminated: a later test hung."""
    import signal

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    state = ["--state-dir", str(tmp_path / "s"), "--listen", endpoint(free_port())]
    assert main(["--model", "default-mixd", *state]) == 2
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_flags_beat_the_environment_which_beats_the_settings_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"prefix": "file/p", "state_dir": str(tmp_path / "file"),
                             "idle_timeout_s": 7}))  # fmt: skip
    monkeypatch.setenv("BRDPN_PREFIX", "env/p")
    monkeypatch.setenv("BRDPN_STATE_DIR", str(tmp_path / "env"))
    argv = ["--settings", str(f), "--router-only", "--check"]
    assert main([*argv, "--state-dir", str(tmp_path / "flag")]) == 0
    got = json.loads(capsys.readouterr().out)
    assert (got["prefix"], got["state_dir"]) == ("env/p", str(tmp_path / "flag"))
    assert got["idle_timeout_s"] == 7  # the file still sets what nothing else does


def test_client_mode_listens_nowhere_by_default(capsys: pytest.CaptureFixture) -> None:
    argv = ["--mode", "client", "--connect", "tcp/127.0.0.1:9", "--router-only", "--check"]
    assert main(argv) == 0
    eff = json.loads(capsys.readouterr().out)["zenoh_effective"]
    assert eff == {"mode": "client", "listen": [], "connect": ["tcp/127.0.0.1:9"]}
    assert main(["--router-only", "--check"]) == 0
    assert json.loads(capsys.readouterr().out)["zenoh_effective"]["listen"] == [
        "tcp/127.0.0.1:7447"
    ]


def test_a_client_mode_override_drops_a_files_listeners(capsys: pytest.CaptureFixture) -> None:
    """docker.json5 listens on 0.0.0.0:7447; `--mode client` over it (the documented
    router setup) must not bind that port, where nothing would answer."""
    from service.zconf import CONFIG_DIR, effective, zenoh_config

    conf = zenoh_config(CONFIG_DIR / "docker.json5", mode="client", connect=["tcp/127.0.0.1:9"])
    assert effective(conf)["listen"] == [] and effective(conf)["mode"] == "client"
    assert effective(zenoh_config(CONFIG_DIR / "docker.json5"))["listen"] == ["tcp/0.0.0.0:7447"]
    assert main(["--router-only", "--check"]) == 0  # --check shows what --router-only runs
    assert json.loads(capsys.readouterr().out)["zenoh_effective"]["mode"] == "router"
