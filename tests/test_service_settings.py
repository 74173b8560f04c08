"""Service settings files: wrong types and bad instance ids are refused naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.server import main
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
