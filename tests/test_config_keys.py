"""Configuration loading (file < environment < --set) and the key space."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.protocol import keys
from shared.protocol.config import ConfigError, load_config, parse_value
from shared.protocol.messages import PoseDomain, ServiceStatus
from shared.transport.service import ServiceConfig


def test_precedence_file_env_set(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('vehicle = "fromfile"\nstatus_period_s = 2.0\n[bus]\nmode = "client"\n')
    cfg = load_config(ServiceConfig, f, env={})
    assert (cfg.vehicle, cfg.status_period_s, cfg.bus.mode) == ("fromfile", 2.0, "client")
    env = {"SETLOC_VEHICLE": "fromenv", "SETLOC_BUS__CONNECT": "tcp/10.1.1.1:7447,tcp/10.1.1.2:7447"}
    cfg = load_config(ServiceConfig, f, env=env)
    assert cfg.vehicle == "fromenv"
    assert cfg.bus.connect == ["tcp/10.1.1.1:7447", "tcp/10.1.1.2:7447"]
    cfg = load_config(ServiceConfig, f, ["vehicle=fromset", "bus.mode=peer"], env=env)
    assert (cfg.vehicle, cfg.bus.mode) == ("fromset", "peer")


def test_errors_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="vehicel: unknown key"):
        load_config(ServiceConfig, None, ["vehicel=x"], env={})
    with pytest.raises(ConfigError, match="status_period_s"):
        load_config(ServiceConfig, None, ["status_period_s=-1"], env={})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(ServiceConfig, tmp_path / "nope.toml", env={})
    bad = tmp_path / "bad.toml"
    bad.write_text("vehicle = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(ServiceConfig, bad, env={})
    with pytest.raises(ConfigError, match="key=value"):
        load_config(ServiceConfig, None, ["novalue"], env={})
    # variables for keys this process does not have are ignored (one environment serves a stack)
    assert load_config(ServiceConfig, None, env={"SETLOC_RUN_DIR": "x"}).vehicle == "car1"


def test_parse_value() -> None:
    assert parse_value("3") == 3 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value('"x"') == "x" and parse_value("plain text") == "plain text"
    assert parse_value("[1, 2]") == [1, 2]


def test_keys() -> None:
    assert keys.stream("car1", "pose/robust") == "setloc/car1/pose/robust"
    assert keys.alive("car1", "horizon", "0") == "setloc/car1/alive/horizon/0"
    assert keys.alive("pool", "sivia_worker", "w3") == "setloc/pool/alive/sivia_worker/w3"
    assert keys.sivia_job_queryable("w3") == "setloc/*/sivia/job/w3"
    assert keys.sivia_job("car1", "w3") == "setloc/car1/sivia/job/w3"
    assert keys.map_key("abc") == "setloc/map/abc"
    assert keys.parse("setloc/car1/gnss/epoch") == ("car1", "gnss/epoch")
    assert keys.model_for_key("setloc/car1/pose") is PoseDomain
    assert keys.model_for_key("setloc/car1/status/horizon/0") is ServiceStatus
    assert keys.model_for_key("setloc/map/pose") is None
    assert keys.model_for_key("other/thing") is None
    for bad in ("map", "pool", "a/b", "", "x*", "a" * 65):
        with pytest.raises(keys.InvalidKey):
            keys.stream(bad, "pose")
    with pytest.raises(keys.InvalidKey, match="unknown stream"):
        keys.stream("car1", "poses")
