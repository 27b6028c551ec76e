"""Deployment settings: Zenoh files with the bus settings on top, the router's settings, TLS files by
role, the certificates `setloc certs` makes, and clear errors for what is missing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID
from pydantic import ValidationError

from deploy.certs import make_certs
from deploy.router import router_config
from shared.protocol.config import ConfigError, load_config
from shared.transport.bus import BusConfig, BusError, zenoh_config
from shared.transport.service import ServiceConfig
from tests.conftest import ROOT, setloc_cli

ZENOH = ROOT / "deploy" / "zenoh"


def get(cfg: BusConfig, key: str):
    return json.loads(zenoh_config(cfg).get_json(key))


@pytest.mark.parametrize("name", ["local", "router", "client", "router-tls", "client-tls"])
def test_every_shipped_zenoh_file_loads(name: str) -> None:
    cfg = BusConfig(config_file=str(ZENOH / f"{name}.json5"))
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "mode") == (
        "router" if name.startswith("router") else "peer" if name == "local" else "client"
    )


def test_the_file_is_a_base_and_explicit_settings_go_on_top() -> None:
    env = {"SETLOC_BUS__CONFIG_FILE": str(ZENOH / "client.json5"), "SETLOC_BUS__CONNECT": "tcp/10.1.2.3:7447"}
    cfg = load_config(ServiceConfig, env=env).bus
    assert get(cfg, "connect/endpoints") == ["tcp/10.1.2.3:7447"]  # the environment's router
    assert get(cfg, "mode") == "client" and get(cfg, "transport/link/tx/lease") == 3000  # the file's
    assert get(cfg.model_copy(update={"lease_ms": 1500}), "transport/link/tx/lease") == 1500
    # without a file: the local default, written out in local.json5
    default = BusConfig()
    for key in ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled"):
        assert get(default, key) == get(BusConfig(config_file=str(ZENOH / "local.json5")), key), key


def test_the_router_listens_where_told_and_never_dials_its_clients_endpoint() -> None:
    local = router_config(BusConfig(connect=["tcp/127.0.0.1:7500"]))
    assert local.mode == "router" and local.listen == ["tcp/127.0.0.1:7500"] and local.connect == []
    assert router_config(BusConfig(), connect=["tcp/10.0.0.2:7447"]).connect == ["tcp/10.0.0.2:7447"]
    # the stack's environment says how the other processes listen and whom they join: not the router
    stack_env = BusConfig(connect=["tcp/127.0.0.1:7500"], listen=["tcp/0.0.0.0:0"])
    assert router_config(stack_env).listen == ["tcp/127.0.0.1:7500"]
    shared_env = BusConfig(
        config_file=str(ZENOH / "router.json5"), connect=["tcp/10.0.0.1:7447"], listen=["tcp/10.0.0.9:0"]
    )
    cfg = router_config(shared_env)
    assert get(cfg, "connect/endpoints") == [] and get(cfg, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    # a client's file inherited from `setloc up --zenoh-config`: in router mode, dialling nobody
    inherited = router_config(BusConfig(config_file=str(ZENOH / "client.json5")))
    assert get(inherited, "mode") == "router" and get(inherited, "connect/endpoints") == []
    assert get(router_config(shared_env, listen=["tcp/10.0.0.1:7448"]), "listen/endpoints") == [
        "tcp/10.0.0.1:7448"
    ]
    assert cfg.tls_role == "router"


def test_certificates_name_their_role_and_the_router_its_addresses(tmp_path: Path) -> None:
    out = make_certs(tmp_path, ["10.0.0.1", "router.example"], ["estimator", "viewer"], days=2)
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["10.0.0.1"]
    assert names.get_values_for_type(x509.DNSName) == ["router.example"]
    for role in ("estimator", "viewer"):
        cert = x509.load_pem_x509_certificate((out / f"{role}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)
        assert (out / f"{role}.key").stat().st_mode & 0o077 == 0, "a private key readable by others"
    with pytest.raises(ValueError, match="router"):
        make_certs(tmp_path / "x", [], ["viewer"])
    with pytest.raises(ValueError, match="not a role"):
        make_certs(tmp_path / "y", ["localhost"], ["viewer", "../etc"])
    assert not (tmp_path / "y").exists(), "a refused role left a partial folder"
    again = make_certs(out, ["10.0.0.1"], ["viewer"])  # --force: keys are replaced, still private
    assert (again / "viewer.key").stat().st_mode & 0o077 == 0


def test_tls_files_follow_the_role_and_missing_ones_are_named(tmp_path: Path) -> None:
    out = make_certs(tmp_path, ["localhost"], ["worker"])
    cfg = BusConfig(tls_dir=str(out), tls_role="worker", connect=["tls/localhost:7447"])
    assert cfg.tls_files() == (str(out / "ca.pem"), str(out / "worker.pem"), str(out / "worker.key"))
    assert get(cfg, "transport/link/tls/enable_mtls") is True
    assert get(cfg, "transport/link/tls/connect_certificate") == str(out / "worker.pem")
    with pytest.raises(BusError, match=r"viewer\.pem"):  # a role without a certificate in the folder
        zenoh_config(BusConfig(tls_dir=str(out), tls_role="viewer"))
    with pytest.raises(ValidationError, match="tls_dir"):
        BusConfig(tls_dir=str(tmp_path / "nowhere"))
    with pytest.raises(ValidationError, match="tls_root_ca"):
        BusConfig(connect=["tls/localhost:7447"])
    with pytest.raises(ValidationError, match="go together"):
        BusConfig(tls_cert=str(out / "worker.pem"))
    with pytest.raises(ConfigError, match="config_file"):
        load_config(ServiceConfig, env={"SETLOC_BUS__CONFIG_FILE": str(tmp_path / "missing.json5")})


def test_a_service_shows_its_roles_certificate() -> None:
    from services.horizon.service import HorizonService
    from services.recorder.service import RecorderService
    from services.sivia_worker.service import SiviaWorker
    from sim_feeder.feeder import SimFeeder

    roles = {c.name: c.role for c in (HorizonService, SiviaWorker, SimFeeder, RecorderService)}
    assert roles == {
        "horizon": "estimator",
        "sivia_worker": "worker",
        "sim_feeder": "sensor",
        "recorder": "viewer",
    }


def test_cli_names_a_missing_zenoh_file_and_makes_certificates(tmp_path: Path) -> None:
    res = setloc_cli("status", "--zenoh-config", str(tmp_path / "no.json5"))
    assert res.returncode == 2 and "no file" in res.stderr
    certs = ("certs", "--out", str(tmp_path / "c"), "--router-name", "localhost")
    res = setloc_cli(*certs)
    assert res.returncode == 0, res.stderr
    assert {p.name for p in (tmp_path / "c").iterdir()} >= {
        "ca.pem",
        "router.pem",
        "sensor.key",
        "viewer.pem",
    }
    again = setloc_cli(*certs)
    assert again.returncode == 2 and "already holds a CA" in again.stderr
