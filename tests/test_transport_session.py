"""The ``[transport]`` security schema: validation with one-line errors, the Zenoh keys it sets,
the password kept out of every config object, the environment hand-over to graph children,
and that today's default (loopback, no security) is unchanged. Sessions that use it across
hosts are in test_transport_security.py."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from impact_hal.errors import ConfigError
from impact_hal.transport import keys
from impact_hal.transport.security import AuthConfig, TlsConfig, access_control
from impact_hal.transport.session import (
    ENV_SECURITY,
    TRANSPORT_KEYS,
    TransportConfig,
    add_transport_arguments,
    free_port,
    transport_from_args,
)

PEM_CERT = "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n"
PEM_KEY = "-----BEGIN PRIVATE KEY-----\nMIGH\n-----END PRIVATE KEY-----\n"


def _write(path: Path, text: str, mode: int = 0o600) -> Path:
    path.write_text(text)
    path.chmod(mode)
    return path


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    """Schema-valid PEM stand-ins (the schema checks files, Zenoh parses them when a link opens)."""
    return {
        "ca": _write(tmp_path / "ca.pem", PEM_CERT, 0o644),
        "cert": _write(tmp_path / "host.pem", PEM_CERT, 0o644),
        "key": _write(tmp_path / "host.key", PEM_KEY),
        "dict": _write(tmp_path / "users.txt", "controller:pw-c\nteleop:pw-t\n\n"),
        "pw": _write(tmp_path / "controller.pw", "pw-c\n"),
    }


def _tls(files: dict[str, Path], **kw: object) -> dict[str, object]:
    return {"ca": str(files["ca"]), "cert": str(files["cert"]), "key": str(files["key"])} | kw


def _auth(files: dict[str, Path], **kw: object) -> dict[str, object]:
    return {"user": "controller", "password_file": str(files["pw"]), "dictionary_file": str(files["dict"])} | kw


def _error(table: dict[str, object]) -> str:
    with pytest.raises(ConfigError) as info:
        TransportConfig.from_mapping(table)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def test_default_stays_loopback_without_security() -> None:
    cfg = TransportConfig.from_mapping({})
    assert cfg == TransportConfig() and not cfg.secured and cfg.security_table() == {}
    s = cfg.settings()
    assert not any(k.startswith(("access_control", "transport/link/tls", "transport/auth")) for k in s)
    assert s["listen/endpoints"] == ["tcp/127.0.0.1:7450", "tcp/127.0.0.1:0"]


def test_wrong_keys_list_the_valid_ones(files: dict[str, Path]) -> None:
    msg = _error({"tsl": {}})
    assert "'tsl'" in msg and all(k in msg for k in TRANSPORT_KEYS)
    msg = _error({"tls": _tls(files, verify="yes")})
    assert "'verify'" in msg and all(k in msg for k in ("ca", "cert", "key", "mutual"))
    msg = _error({"auth": _auth(files, passwd_file="x")})
    assert "'passwd_file'" in msg and all(k in msg for k in ("user", "password_file", "dictionary_file"))
    assert "required" in _error({"tls": {"cert": str(files["cert"]), "key": str(files["key"])}})


def test_file_errors_name_the_file(files: dict[str, Path], tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "host.pem"
    msg = _error({"tls": _tls(files, cert=str(missing))})
    assert "transport.tls.cert" in msg and f"no such file: {missing}" in msg
    msg = _error({"tls": _tls(files, ca=str(files["key"]))})
    assert "not a PEM certificate" in msg and str(files["key"]) in msg
    msg = _error({"tls": _tls(files, key=str(_write(tmp_path / "cert_as.key", PEM_CERT)))})
    assert "not a PEM private key" in msg
    files["key"].chmod(0o644)
    assert "chmod 600" in _error({"tls": _tls(files)})
    files["pw"].chmod(0o640)
    assert "chmod 600" in _error({"auth": _auth(files)})
    files["pw"].chmod(0o600)
    assert "no such file" in _error({"auth": _auth(files, dictionary_file=str(tmp_path / "users.none"))})


def test_no_password_in_the_config_file(files: dict[str, Path]) -> None:
    msg = _error({"auth": {"user": "controller", "password": "hunter2"}})
    assert "password_file" in msg and "hunter2" not in msg
    assert "both" in _error({"auth": {"user": "controller"}})
    _write(files["pw"], "\n")
    assert "is empty" in _error({"auth": _auth(files)})


def test_dictionary_and_peer_mode_checks(files: dict[str, Path]) -> None:
    _write(files["dict"], "controller:pw-c\nteleop\n")
    assert "line 2" in _error({"auth": _auth(files)})
    _write(files["dict"], "controller:pw-c\nteleop:pw-t\n")
    # peers both open and accept links: a node needs its credentials and the dictionary
    assert "peer mode" in _error({"auth": {"dictionary_file": str(files["dict"])}})
    assert "peer mode" in _error({"auth": {"user": "controller", "password_file": str(files["pw"])}})
    assert "not in" in _error({"auth": _auth(files, user="recorder")})
    auth = {"user": "teleop", "password_file": str(files["pw"])}
    client = TransportConfig.from_mapping({"mode": "client", "connect": "tcp/10.0.0.2:7447", "auth": auth})
    assert client.auth == AuthConfig("teleop", files["pw"])


def test_commanders_need_an_identity_to_check(files: dict[str, Path]) -> None:
    assert "cn:<certificate" in _error({"commanders": ["teleop"]})
    assert "list" in _error({"commanders": "cn:teleop"})
    assert "mutual" in _error({"commanders": ["cn:teleop"]})
    assert "mutual" in _error({"tls": _tls(files, mutual=False), "commanders": ["cn:teleop"]})
    assert "dictionary_file" in _error({"tls": _tls(files), "commanders": ["user:teleop"]})
    assert "only applies with" in _error({"trust_loopback": False})
    cfg = TransportConfig.from_mapping(
        {"tls": _tls(files), "auth": _auth(files), "commanders": ["cn:teleop", "user:policy", "cn:teleop"]}
    )
    assert cfg.commanders == ("cn:teleop", "user:policy") and cfg.secured


def test_tls_endpoints_need_the_tls_table(files: dict[str, Path]) -> None:
    assert "tls/0.0.0.0:7451" in _error({"listen": ["tls/0.0.0.0:7451"]})
    parser = argparse.ArgumentParser()
    add_transport_arguments(parser)
    with pytest.raises(ConfigError, match="need a `tls` table"):
        transport_from_args(parser.parse_args(["--listen", "tls/0.0.0.0:7451"]), TransportConfig())
    base = TransportConfig.from_mapping({"tls": _tls(files)})
    cfg = transport_from_args(parser.parse_args(["--listen", "tls/0.0.0.0:7451"]), base)
    assert cfg.listen == ("tls/0.0.0.0:7451",) and cfg.tls == base.tls


def test_zenoh_keys_and_the_password_only_at_open(files: dict[str, Path]) -> None:
    cfg = TransportConfig.from_mapping(
        {"listen": ["tls/0.0.0.0:7451"], "tls": _tls(files), "auth": _auth(files), "commanders": ["cn:teleop"]}
    )
    s = cfg.settings()
    cert, key = str(files["cert"]), str(files["key"])
    assert s["transport/link/tls/root_ca_certificate"] == str(files["ca"])
    assert s["transport/link/tls/enable_mtls"] is True  # both sides need it, or a client shows no certificate
    for side in ("listen", "connect"):
        assert s[f"transport/link/tls/{side}_certificate"] == cert
        assert s[f"transport/link/tls/{side}_private_key"] == key
    assert s["transport/auth/usrpwd/user"] == "controller"
    assert s["transport/auth/usrpwd/dictionary_file"] == str(files["dict"])
    assert "pw-c" not in json.dumps(s) and "pw-c" not in repr(cfg) and "pw-c" not in json.dumps(cfg.security_table())
    assert cfg.to_zenoh().get_json("transport/auth/usrpwd/password") == '"pw-c"'
    assert s["listen/endpoints"][-1] == "tls/0.0.0.0:7451"


def test_access_control_rules() -> None:
    acl = access_control(("cn:teleop", "user:policy"))
    assert acl["enabled"] and acl["default_permission"] == "allow"
    (deny,) = [r for r in acl["rules"] if r["permission"] == "deny"]
    assert deny["key_exprs"] == ["impact/*/target", "impact/*/command"]
    assert {keys.target("r1"), keys.command("r1")} == {k.replace("*", "r1") for k in deny["key_exprs"]}
    assert deny["messages"] == ["put", "delete"] and deny["flows"] == ["ingress"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["commanders_cn"]["cert_common_names"] == ["teleop"]
    assert subjects["commanders_user"]["usernames"] == ["policy"]
    assert subjects["this_host"]["link_protocols"] == ["tcp"] and "lo" in subjects["this_host"]["interfaces"]
    policies = {p["id"]: p for p in acl["policies"]}
    assert policies["only_commanders"]["subjects"] == ["everyone"]
    assert set(policies["commanders"]["subjects"]) == {"commanders_cn", "commanders_user", "this_host"}
    strict = access_control((), trust_loopback=False)  # nobody may command
    assert [p["id"] for p in strict["policies"]] == ["only_commanders"] and len(strict["rules"]) == 1


def test_security_reaches_graph_children_through_the_environment(files: dict[str, Path]) -> None:
    cfg = TransportConfig.from_mapping(
        {"tls": _tls(files), "auth": _auth(files), "commanders": ["user:teleop"], "trust_loopback": False}
    )
    env = {ENV_SECURITY: json.dumps(cfg.security_table())}
    assert TransportConfig().with_env(env) == cfg
    assert TransportConfig.from_mapping({"tls": _tls(files)}).with_env({ENV_SECURITY: "{}"}) == TransportConfig()
    with pytest.raises(ConfigError, match=ENV_SECURITY):
        TransportConfig().with_env({ENV_SECURITY: "{not json"})
    with pytest.raises(ConfigError, match="keys from"):
        TransportConfig().with_env({ENV_SECURITY: '{"mode": "client"}'})


def test_zenoh_opens_a_session_with_auth_and_access_control(files: dict[str, Path]) -> None:
    """Zenoh itself accepts the generated usrpwd and access_control config (it checks both at open)."""
    pytest.importorskip("zenoh")
    from impact_hal.transport.session import open_session

    cfg = TransportConfig(
        port=free_port(),
        auth=AuthConfig("controller", files["pw"], files["dict"]),
        commanders=("user:teleop",),
        tls=TlsConfig(files["ca"], files["cert"], files["key"]),
    )
    session = open_session(cfg)
    try:
        assert str(session.info.zid())
    finally:
        session.close()


def test_the_commented_block_in_franka_real_validates(tmp_path: Path) -> None:
    """configs/franka_real.toml's commented [transport] example, uncommented, is a valid table."""
    import re
    import tomllib

    text = (Path(__file__).resolve().parents[1] / "configs" / "franka_real.toml").read_text()
    lines = [ln[2:] for ln in text.splitlines() if re.match(r"^# (\[transport|[a-z_]+ = )", ln)]
    table = tomllib.loads("\n".join(lines).replace("/etc/impact", str(tmp_path)))["transport"]
    for sub, name, body in (
        ("tls", "ca.pem", PEM_CERT),
        ("tls", "controller.pem", PEM_CERT),
        ("tls", "controller.key", PEM_KEY),
        ("auth", "controller.pw", "pw-c\n"),
        ("auth", "users.txt", "controller:pw-c\nteleop:pw-t\n"),
    ):
        (tmp_path / sub).mkdir(exist_ok=True)
        _write(tmp_path / sub / name, body)
    cfg = TransportConfig.from_mapping(table)
    assert cfg.commanders == ("cn:teleop-host", "cn:policy-gpu") and cfg.tls is not None and cfg.tls.mutual
    assert cfg.auth is not None and cfg.auth.users == ("controller", "teleop")
