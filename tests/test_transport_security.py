"""Wire security on loopback, with certificates made here by the ``openssl`` CLI: the real
controller node (mock backend) behind Zenoh mutual TLS or user/password plus access control.
A commander's targets reach it and are applied; a client without credentials cannot connect,
and a client that connects but is not a commander never gets a target to the controller
(its other publications do arrive, so it was connected and the filter is on the command key)."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")
if shutil.which("openssl") is None:
    pytest.skip("the certificates are made with the openssl CLI, which is not installed", allow_module_level=True)

from test_nodes_util import wait_for

from impact_hal.config import ImpactConfig
from impact_hal.nodes.controller import ControllerNode, ControllerOptions
from impact_hal.transport import keys
from impact_hal.transport.errors import TransportError
from impact_hal.transport.node import Node
from impact_hal.transport.security import AuthConfig, TlsConfig
from impact_hal.transport.session import TransportConfig, free_port
from impact_hal.types import ImpedanceTarget, Pose

ROBOT = "panda"
PROBE = f"impact/{ROBOT}/security_probe"  # not a command key: anyone connected may put on it


def _openssl(*args: str | Path) -> None:
    subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True)


def _ca(d: Path, name: str) -> tuple[Path, Path]:
    key, pem = d / f"{name}.key", d / f"{name}.pem"
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", key, "-out", pem, "-days", "2", "-subj", f"/CN={name}",
        "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )  # fmt: skip
    return pem, key


def _cert(d: Path, ca: tuple[Path, Path], cn: str, stem: str | None = None) -> tuple[Path, Path]:
    """A host certificate signed by `ca`, usable to listen and to connect, valid for 127.0.0.1."""
    stem = stem or cn
    key, csr, pem, ext = (d / f"{stem}.{s}" for s in ("key", "csr", "pem", "ext"))
    ext.write_text(
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", key, "-out", csr, "-subj", f"/CN={cn}",
    )  # fmt: skip
    _openssl(
        "x509", "-req", "-in", csr, "-CA", ca[0], "-CAkey", ca[1], "-CAcreateserial",
        "-out", pem, "-days", "2", "-extfile", ext,
    )  # fmt: skip
    key.chmod(0o600)
    return pem, key


@dataclasses.dataclass(frozen=True)
class Pki:
    ca: Path
    certs: dict[str, tuple[Path, Path]]  # name -> (cert, key)
    dictionary: Path
    passwords: dict[str, Path]  # user -> password file

    def tls(self, name: str | None, *, mutual: bool = True, ca: Path | None = None) -> TlsConfig:
        if name is None:
            return TlsConfig(ca or self.ca, mutual=False)
        cert, key = self.certs[name]
        return TlsConfig(ca or self.ca, cert, key, mutual=mutual)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    d = tmp_path_factory.mktemp("pki")
    ca = _ca(d, "impact-test-ca")
    rogue_ca = _ca(d, "rogue-ca")
    certs = {n: _cert(d, ca, n) for n in ("controller", "teleop", "observer")}
    certs["rogue_teleop"] = _cert(d, rogue_ca, "teleop", stem="rogue_teleop")  # the commander's CN, wrong CA
    users = {"controller": "pw-controller-7f3a", "teleop": "pw-teleop-91c2", "observer": "pw-observer-44d0"}
    dictionary = d / "users.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    dictionary.chmod(0o600)
    passwords = {}
    for user, pwd in [*users.items(), ("wrong", "not-the-password")]:
        passwords[user] = f = d / f"{user}.pw"
        f.write_text(pwd + "\n")
        f.chmod(0o600)
    return Pki(ca[0], certs, dictionary, passwords)


class Controller:
    """The controller node on the mock backend with `transport`, ticked by the test, and a raw
    subscriber on its session that counts every target and probe that reaches it."""

    def __init__(self, transport: TransportConfig) -> None:
        config = dataclasses.replace(ImpactConfig(robot=ROBOT), cameras=())
        self.node = ControllerNode(
            config, ControllerOptions(state_rate=100.0, camera_fps=0.0), name="controller", transport=transport
        )
        self.targets: list[bytes] = []
        self.commands: list[bytes] = []
        self.probes: list[bytes] = []
        s = self.node.session
        self._subs = [
            s.declare_subscriber(keys.target(ROBOT), lambda m: self.targets.append(m.payload.to_bytes())),
            s.declare_subscriber(keys.command(ROBOT), lambda m: self.commands.append(m.payload.to_bytes())),
            s.declare_subscriber(PROBE, lambda m: self.probes.append(m.payload.to_bytes())),
        ]
        self.node.tick()
        self.home: Pose = self.node.loop.last_state.tcp_pose  # type: ignore[union-attr]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.node.on_stop()
        self.node.close()


@pytest.fixture
def controller_factory() -> Iterator[Callable[[TransportConfig], Controller]]:
    made: list[Controller] = []

    def make(transport: TransportConfig) -> Controller:
        made.append(Controller(transport))
        return made[-1]

    yield make
    for c in made:
        c.close()


def _client(name: str, endpoint: str, tls: TlsConfig | None = None, auth: AuthConfig | None = None) -> Node:
    transport = TransportConfig(mode="client", port=0, connect=(endpoint,), tls=tls, auth=auth)
    return Node(name, ROBOT, transport=transport, health_period=None)


def _drive(ctrl: Controller, client: Node, dx: float) -> tuple[int, Pose]:
    """`client` puts probes until one reaches the controller (it is connected and routed), then
    20 targets at `dx` from home, one (undecodable) put on the command key and a last probe;
    returns the targets + commands that reached the controller by the time that last probe did
    (+0.2 s), and the pose sent."""
    pose = Pose(ctrl.home.position + np.array([dx, 0.0, 0.0]), ctrl.home.quaternion)
    pub = client.publisher(keys.target(ROBOT), ImpedanceTarget)
    before_t, before_c, before_p = len(ctrl.targets), len(ctrl.commands), len(ctrl.probes)

    def probe() -> bool:
        client.session.put(PROBE, client.name.encode())
        return wait_for(lambda: len(ctrl.probes) > before_p, 0.1)

    assert wait_for(probe, 10.0), f"{client.name}: connected, but its probe never reached the controller"
    for _ in range(20):
        pub.put(ImpedanceTarget(pose, 400.0))
        ctrl.node.tick()
        time.sleep(0.005)
    client.session.put(keys.command(ROBOT), b"not a claim")
    mark = len(ctrl.probes)
    client.session.put(PROBE, b"last")
    assert wait_for(lambda: len(ctrl.probes) > mark, 5.0)
    time.sleep(0.2)
    for _ in range(5):
        ctrl.node.tick()
    return len(ctrl.targets) - before_t + len(ctrl.commands) - before_c, pose


def _got_through(arrived: int, sent: int = 21) -> bool:
    """Most of a commander's `sent` puts arrived: targets are best-effort (congestion DROP), so
    a loaded machine may lose one; a client the ACL denies gets none (asserted as 0)."""
    return sent // 2 < arrived <= sent


def _applied(ctrl: Controller, pose: Pose) -> bool:
    target = ctrl.node.loop.target
    return target is not None and bool(np.allclose(target.pose.position, pose.position, atol=1e-9))


def test_mutual_tls_only_commander_certificates_drive_the_controller(
    pki: Pki, controller_factory: Callable[[TransportConfig], Controller]
) -> None:
    tls_ep = f"tls/127.0.0.1:{free_port()}"
    ctrl = controller_factory(
        TransportConfig(port=free_port(), listen=(tls_ep,), tls=pki.tls("controller"), commanders=("cn:teleop",))
    )
    # no client certificate, or one from another CA (with the commander's CN): the handshake fails
    for name, tls in (("no_cert", pki.tls(None)), ("rogue", pki.tls("rogue_teleop", ca=pki.ca))):
        with pytest.raises(TransportError, match="cannot open a zenoh session"):
            _client(name, tls_ep, tls)
    # a certificate of our CA whose CN is not a commander: connected, but no target gets through
    observer = _client("observer", tls_ep, pki.tls("observer"))
    try:
        arrived, pose = _drive(ctrl, observer, 0.01)
    finally:
        observer.close()
    assert arrived == 0
    assert not _applied(ctrl, pose) and ctrl.node.inbox.latest is None
    # the commander's certificate: its targets arrive and the controller applies them
    teleop = _client("teleop", tls_ep, pki.tls("teleop"))
    try:
        arrived, pose = _drive(ctrl, teleop, 0.02)
        assert _got_through(arrived)
        assert wait_for(lambda: (ctrl.node.tick(), _applied(ctrl, pose))[1], 2.0, 0.0)
    finally:
        teleop.close()


def test_password_authentication_and_user_commanders(
    pki: Pki, controller_factory: Callable[[TransportConfig], Controller]
) -> None:
    """Server-side TLS (encryption, the controller's identity) plus user/password (the client's)."""
    tls_ep = f"tls/127.0.0.1:{free_port()}"
    auth = AuthConfig("controller", pki.passwords["controller"], pki.dictionary)
    ctrl = controller_factory(
        TransportConfig(
            port=free_port(),
            listen=(tls_ep,),
            tls=pki.tls("controller", mutual=False),
            auth=auth,
            commanders=("user:teleop",),
        )
    )
    server_only = pki.tls(None)
    for name, client_auth in (
        ("no_password", None),
        ("wrong_password", AuthConfig("teleop", pki.passwords["wrong"])),
        ("unknown_user", AuthConfig("mallory", pki.passwords["teleop"])),
    ):
        with pytest.raises(TransportError, match="cannot open a zenoh session"):
            _client(name, tls_ep, server_only, client_auth)
    observer = _client("observer", tls_ep, server_only, AuthConfig("observer", pki.passwords["observer"]))
    try:
        arrived, pose = _drive(ctrl, observer, 0.01)
    finally:
        observer.close()
    assert arrived == 0 and not _applied(ctrl, pose)
    teleop = _client("teleop", tls_ep, server_only, AuthConfig("teleop", pki.passwords["teleop"]))
    try:
        arrived, pose = _drive(ctrl, teleop, 0.02)
        assert _got_through(arrived)
        assert wait_for(lambda: (ctrl.node.tick(), _applied(ctrl, pose))[1], 2.0, 0.0)
    finally:
        teleop.close()


@pytest.mark.parametrize("trust_loopback", [True, False])
def test_loopback_tcp_counts_as_this_host_only_with_trust_loopback(
    pki: Pki, controller_factory: Callable[[TransportConfig], Controller], trust_loopback: bool
) -> None:
    """This host's own nodes meet on plain TCP over loopback (the rendezvous port) and relay a
    remote commander's targets to each other; `trust_loopback = false` makes them commanders
    only by certificate or user name like everyone else."""
    port = free_port()
    ctrl = controller_factory(
        TransportConfig(
            port=port,
            listen=(f"tls/127.0.0.1:{free_port()}",),
            tls=pki.tls("controller"),
            commanders=("cn:teleop",),
            trust_loopback=trust_loopback,
        )
    )
    local = _client("local", f"tcp/127.0.0.1:{port}")
    try:
        arrived, pose = _drive(ctrl, local, 0.01)
    finally:
        local.close()
    assert _got_through(arrived) if trust_loopback else arrived == 0
    assert wait_for(lambda: (ctrl.node.tick(), _applied(ctrl, pose))[1], 0.5, 0.0) is trust_loopback


def test_the_controller_relays_a_commanders_targets_to_the_nodes_of_its_host(
    pki: Pki, controller_factory: Callable[[TransportConfig], Controller]
) -> None:
    """A recorder beside the controller (same secured config, loopback only) hears the remote
    commander's targets through the controller, and never an observer's: those are dropped
    where they enter the graph."""
    from impact_hal.transport.session import open_session

    tls_ep = f"tls/127.0.0.1:{free_port()}"
    host = TransportConfig(port=free_port(), tls=pki.tls("controller"), commanders=("cn:teleop",))
    ctrl = controller_factory(dataclasses.replace(host, listen=(tls_ep,)))
    recorder = open_session(host)
    heard: list[bytes] = []
    sub = recorder.declare_subscriber(keys.target(ROBOT), lambda m: heard.append(m.payload.to_bytes()))
    try:
        assert wait_for(lambda: len(list(recorder.info.peers_zid())) >= 1, 10.0)
        for name, expected in (("observer", 0), ("teleop", 20)):  # targets heard by the recorder
            client = _client(name, tls_ep, pki.tls(name))
            before = len(heard)
            try:
                arrived, _ = _drive(ctrl, client, 0.01)
            finally:
                client.close()
            assert _got_through(arrived) if expected else arrived == 0
            n = arrived - 1 if expected else 0  # the targets among them (one put was on the command key)
            assert wait_for(lambda n=n, b=before: len(heard) - b >= n, 2.0)
            time.sleep(0.1)
            assert len(heard) - before == n, name
    finally:
        sub.undeclare()
        recorder.close()
