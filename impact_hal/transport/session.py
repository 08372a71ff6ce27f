"""Zenoh session defaults: one machine, loopback, no router; routers on other hosts by config.

Peer mode (default). Every node listens on an ephemeral loopback port *and* tries to listen on
the well-known rendezvous port ``tcp/127.0.0.1:7450``, and every node connects to that port:

- whichever node starts first binds the rendezvous port; for the others the bind fails, which
  is not an error (``listen/exit_on_failure = false``);
- connects to the rendezvous port are retried forever in the background, so a node may start
  before any other; gossip scouting (on, single hop) tells every peer the others' ephemeral
  locators, so the graph becomes a full mesh and survives the rendezvous holder's exit;
- after the holder exits, the next node to start binds the freed port, and the running nodes'
  connect retries (<= 1 s apart) reach it there: any node may start or stop in any order;
- multicast scouting is off: nothing leaves loopback and two graphs on different rendezvous
  ports never meet (tests use a free port each).

7450 rather than Zenoh's 7447 so a ``zenohd`` on the same host does not clash. Across
machines, add router endpoints with ``connect`` (peer mode keeps the local mesh) or use
``mode = "client"`` to talk only through the routers. The same settings come from the
``[transport]`` TOML table, command-line flags, or ``IMPACT_ZENOH_*`` environment variables.

Across hosts, ``tls``, ``auth`` and ``commanders`` secure the wire (`impact_hal.transport.security`,
docs/real_robot.md): none of them is set by default, and without them nothing above changes.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from impact_hal.errors import ConfigError
from impact_hal.transport.errors import TransportError
from impact_hal.transport.security import AuthConfig, TlsConfig, access_control, check_security, parse_commanders

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "DEFAULT_PORT",
    "TRANSPORT_KEYS",
    "TransportConfig",
    "add_transport_arguments",
    "free_port",
    "open_session",
    "transport_from_args",
]

DEFAULT_PORT = 7450
MODES = ("peer", "client")
ENV_MODE, ENV_PORT, ENV_CONNECT, ENV_LISTEN, ENV_SECURITY = (
    "IMPACT_ZENOH_MODE",
    "IMPACT_ZENOH_PORT",
    "IMPACT_ZENOH_CONNECT",
    "IMPACT_ZENOH_LISTEN",
    "IMPACT_ZENOH_SECURITY",  # JSON of the tls / auth / commanders / trust_loopback keys (file paths, no secret)
)
TRANSPORT_KEYS = (
    "mode",
    "port",
    "connect",
    "listen",
    "multicast",
    "zenoh",
    "tls",
    "auth",
    "commanders",
    "trust_loopback",
)
SECURITY_KEYS = ("tls", "auth", "commanders", "trust_loopback")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")
_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
# Zenoh's tx queues hold 2 batches per priority; with congestion "drop" a publisher whose queue
# stays full for 1 ms loses the message. Deeper queues for the priorities we stream on absorb
# a descheduled tx thread (10-20 ms on a loaded machine) without ever blocking the publisher;
# batches are allocated lazily. `data` holds a 640x480 rgb8 frame (15 batches of 64 KiB).
QUEUE_SIZES = {"real_time": 8, "interactive_high": 8, "data_high": 16, "data": 16}  # zenoh caps each at 16


@dataclass(frozen=True)
class TransportConfig:
    """How a node's Zenoh session finds the others.

    `port` is the loopback rendezvous port (0 disables the rendezvous: then give `connect`
    or `listen`); `connect` adds endpoints such as routers on other hosts
    (``tcp/10.0.0.2:7447``); `listen` adds listen endpoints (``tcp/0.0.0.0:7450`` to accept
    peers from other hosts); `multicast` enables UDP multicast scouting on the LAN; `extra`
    sets raw Zenoh config keys last (e.g. ``{"transport/shared_memory/enabled": True}``).

    Security (all off by default; `impact_hal.transport.security`): `tls` (PEM files, mutual
    TLS), `auth` (user/password files), `commanders` (``"cn:<CN>"`` / ``"user:<name>"``: the only
    peers whose put on ``impact/*/target`` and ``impact/*/command`` this session accepts; None =
    no access control), `trust_loopback` (plain TCP on the loopback interface, i.e. this host's
    own nodes, counts as a commander).
    """

    mode: str = "peer"
    port: int = DEFAULT_PORT
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast: bool = False
    extra: Mapping[str, Any] = field(default_factory=dict)
    tls: TlsConfig | None = None
    auth: AuthConfig | None = None
    commanders: tuple[str, ...] | None = None
    trust_loopback: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"transport.mode must be one of {list(MODES)}, got {self.mode!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(f"transport.port must be an int in [0, 65535] (0 = no rendezvous), got {self.port!r}")
        for name in ("connect", "listen"):
            eps = getattr(self, name)
            if isinstance(eps, str):
                eps = (eps,)
            eps = tuple(eps)
            for ep in eps:
                if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                    raise ConfigError(f"transport.{name}: {ep!r} is not a Zenoh endpoint like 'tcp/192.168.1.10:7447'")
            object.__setattr__(self, name, eps)
        if not isinstance(self.multicast, bool):
            raise ConfigError(f"transport.multicast must be true or false, got {self.multicast!r}")
        if self.mode == "client" and not self.connect and self.port == 0:
            raise ConfigError("transport: client mode needs `connect` endpoints (routers) or a rendezvous `port`")
        if self.mode == "peer" and self.port == 0 and not (self.connect or self.listen or self.multicast):
            raise ConfigError("transport: with port = 0 give `connect`, `listen` or `multicast = true`")
        if self.tls is not None and not isinstance(self.tls, TlsConfig):
            raise ConfigError(f"transport.tls must be a TlsConfig, got {type(self.tls).__name__}")
        if self.auth is not None and not isinstance(self.auth, AuthConfig):
            raise ConfigError(f"transport.auth must be an AuthConfig, got {type(self.auth).__name__}")
        if self.commanders is not None:
            object.__setattr__(self, "commanders", parse_commanders(self.commanders))
        if not isinstance(self.trust_loopback, bool):
            raise ConfigError(f"transport.trust_loopback must be true or false, got {self.trust_loopback!r}")
        check_security(self.mode, (*self.connect, *self.listen), self.tls, self.auth, self.commanders)

    @property
    def secured(self) -> bool:
        """Whether any of `tls`, `auth`, `commanders` is set."""
        return self.tls is not None or self.auth is not None or self.commanders is not None

    @property
    def rendezvous(self) -> str | None:
        """The loopback rendezvous endpoint, or None when disabled."""
        return f"tcp/127.0.0.1:{self.port}" if self.port else None

    def settings(self) -> dict[str, Any]:
        """The Zenoh config keys this config sets (path -> JSON value); see `to_zenoh`."""
        rv = [self.rendezvous] if self.rendezvous else []
        out: dict[str, Any] = {
            "mode": self.mode,
            "scouting/multicast/enabled": self.multicast,
        }
        out |= {f"transport/link/tx/queue/size/{prio}": n for prio, n in QUEUE_SIZES.items()}
        if self.mode == "peer":
            out |= {
                "listen/endpoints": [*rv, "tcp/127.0.0.1:0", *self.listen],
                "listen/exit_on_failure": False,
                # 0 = one bind attempt: with any bind retry pending, zenoh 1.10's session.close()
                # hangs for 10 s. The next node to start takes a freed rendezvous port instead.
                "listen/timeout_ms": 0,
                "connect/endpoints": [*rv, *self.connect],
                "connect/exit_on_failure": False,
                "connect/timeout_ms": -1,
                "connect/retry": _RETRY,
                "scouting/gossip/enabled": True,
                "scouting/gossip/multihop": False,
            }
        else:
            out |= {
                "listen/endpoints": list(self.listen),
                "connect/endpoints": list(self.connect) or rv,
            }
        if self.tls is not None:
            out |= self.tls.settings()
        if self.auth is not None:
            out |= self.auth.settings()
        if self.commanders is not None:
            out["access_control"] = access_control(self.commanders, self.trust_loopback)
        out |= dict(self.extra)
        return out

    def to_zenoh(self) -> zenoh.Config:
        """A `zenoh.Config` with `settings()` applied over Zenoh's defaults, plus the password
        (read from its file now: it is never part of `settings()`)."""
        import zenoh

        cfg = zenoh.Config()
        items = self.settings()
        if self.auth is not None and self.auth.user is not None:
            items["transport/auth/usrpwd/password"] = self.auth.password()
        for key, value in items.items():
            try:
                cfg.insert_json5(key, json.dumps(value))
            except Exception as exc:  # zenoh raises ZError for unknown keys / bad values
                shown = "***" if key.endswith("/password") else repr(value)
                raise ConfigError(f"transport: zenoh rejected {key} = {shown}: {exc}") from None
        return cfg

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], where: str = "[transport]") -> TransportConfig:
        """From a TOML table: ``mode``, ``port``, ``connect``, ``listen``, ``multicast``, ``zenoh``,
        and the security keys ``tls``, ``auth``, ``commanders``, ``trust_loopback``."""
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where} must be a table")
        unknown = sorted(set(table) - set(TRANSPORT_KEYS))
        if unknown:
            raise ConfigError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(TRANSPORT_KEYS)}")
        try:
            kw = {k: v for k, v in table.items() if k not in ("zenoh", *SECURITY_KEYS)}
            for k in ("connect", "listen"):
                if k in kw:
                    kw[k] = (kw[k],) if isinstance(kw[k], str) else tuple(kw[k])
            if "zenoh" in table:
                if not isinstance(table["zenoh"], Mapping):
                    raise ConfigError("`zenoh` must be a table of raw zenoh config keys")
                kw["extra"] = dict(table["zenoh"])
            return cls(**kw, **_security_kwargs(table))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None

    def security_table(self) -> dict[str, Any]:
        """The security keys as a ``[transport]`` table (absolute file paths, no secret): what
        `with_env` reads from ``IMPACT_ZENOH_SECURITY``, so a graph hands them to its nodes."""
        out: dict[str, Any] = {}
        if self.tls is not None:
            out["tls"] = self.tls.to_mapping()
        if self.auth is not None:
            out["auth"] = self.auth.to_mapping()
        if self.commanders is not None:
            out |= {"commanders": list(self.commanders), "trust_loopback": self.trust_loopback}
        return out

    def with_env(self, environ: Mapping[str, str] | None = None) -> TransportConfig:
        """Apply ``IMPACT_ZENOH_MODE / _PORT / _CONNECT / _LISTEN`` (comma-separated) overrides, and
        ``IMPACT_ZENOH_SECURITY`` (JSON of `security_table`), which replaces all security keys."""
        env = os.environ if environ is None else environ
        kw: dict[str, Any] = {}
        if env.get(ENV_SECURITY):
            try:
                table = json.loads(env[ENV_SECURITY])
            except ValueError:
                raise ConfigError(f"{ENV_SECURITY} must be a JSON object, got {env[ENV_SECURITY]!r}") from None
            if not isinstance(table, dict) or set(table) - set(SECURITY_KEYS):
                raise ConfigError(f"{ENV_SECURITY} must be a JSON object with keys from {list(SECURITY_KEYS)}")
            try:
                kw |= {"tls": None, "auth": None, "commanders": None, "trust_loopback": True} | _security_kwargs(table)
            except ConfigError as exc:
                raise ConfigError(f"{ENV_SECURITY}: {exc}") from None
        if env.get(ENV_MODE):
            kw["mode"] = env[ENV_MODE]
        if env.get(ENV_PORT):
            try:
                kw["port"] = int(env[ENV_PORT])
            except ValueError:
                raise ConfigError(f"{ENV_PORT} must be an integer, got {env[ENV_PORT]!r}") from None
        for var, key in ((ENV_CONNECT, "connect"), (ENV_LISTEN, "listen")):
            if env.get(var):
                kw[key] = tuple(e.strip() for e in env[var].split(",") if e.strip())
        return replace(self, **kw) if kw else self


def _security_kwargs(table: Mapping[str, Any]) -> dict[str, Any]:
    """`TransportConfig` keyword arguments from a table's ``tls``, ``auth``, ``commanders``, ``trust_loopback``."""
    kw: dict[str, Any] = {}
    if "tls" in table:
        kw["tls"] = TlsConfig.from_mapping(table["tls"])
    if "auth" in table:
        kw["auth"] = AuthConfig.from_mapping(table["auth"])
    if "commanders" in table:
        kw["commanders"] = parse_commanders(table["commanders"])
    if "trust_loopback" in table:
        if "commanders" not in table:
            raise ConfigError("`trust_loopback` only applies with `commanders`")
        kw["trust_loopback"] = table["trust_loopback"]
    return kw


def add_transport_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-mode``, ``--zenoh-port``, ``--connect``, ``--listen`` to a node's CLI."""
    g = parser.add_argument_group("transport (zenoh)")
    g.add_argument("--zenoh-mode", choices=MODES, help="peer (default) or client (through routers only)")
    g.add_argument("--zenoh-port", type=int, help=f"loopback rendezvous port (default {DEFAULT_PORT}; 0 = none)")
    g.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="extra endpoint to connect to, e.g. tcp/10.0.0.2:7447"
    )
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="extra endpoint to listen on")


def transport_from_args(args: argparse.Namespace, base: TransportConfig | None = None) -> TransportConfig:
    """Config from defaults (or `base`), then environment, then command-line flags."""
    cfg = (base or TransportConfig()).with_env()
    kw: dict[str, Any] = {}
    if getattr(args, "zenoh_mode", None):
        kw["mode"] = args.zenoh_mode
    if getattr(args, "zenoh_port", None) is not None:
        kw["port"] = args.zenoh_port
    if getattr(args, "connect", None):
        kw["connect"] = (*cfg.connect, *args.connect)
    if getattr(args, "listen", None):
        kw["listen"] = (*cfg.listen, *args.listen)
    return replace(cfg, **kw) if kw else cfg


def open_session(config: TransportConfig | None = None) -> zenoh.Session:
    """Open a Zenoh session with `config` (default: `TransportConfig().with_env()`)."""
    try:
        import zenoh
    except ImportError as exc:
        raise TransportError("the transport needs eclipse-zenoh: pip install 'impact_hal[transport]'") from exc
    cfg = config if config is not None else TransportConfig().with_env()
    try:
        return zenoh.open(cfg.to_zenoh())
    except zenoh.ZError as exc:
        st = cfg.settings()
        where = f"mode {cfg.mode}, connect {st.get('connect/endpoints')}, listen {st.get('listen/endpoints')}"
        hint = " (is the router running and reachable?)" if cfg.mode == "client" else ""
        raise TransportError(f"cannot open a zenoh session ({where}): {exc}{hint}") from exc


def free_port() -> int:
    """A TCP port free on loopback right now (for tests and benchmarks: one graph per port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
