"""Wire security across hosts: Zenoh TLS (mutual), user/password authentication and the access
control that lets only the configured commanders put on the command keys.

The ``[transport]`` table's ``tls``, ``auth``, ``commanders`` and ``trust_loopback`` keys
(docs/real_robot.md, "Securing the wire across hosts") map to Zenoh 1.x config as follows:

- ``tls = {ca, cert, key, mutual}`` -> ``transport/link/tls``: ``root_ca_certificate``; the one
  certificate/key pair of this host as both ``listen_*`` and ``connect_*``; ``enable_mtls``,
  which Zenoh needs on *both* sides (a connecting side without it presents no certificate);
- ``auth = {user, password_file, dictionary_file}`` -> ``transport/auth/usrpwd``. Zenoh's
  user/password check is one-way: the side that opens a link proves ``user`` to the side that
  accepts it, which looks the user up in its ``dictionary_file``. The password is read from its
  file when the session opens and never held by a config object or written to a config file;
- ``commanders = ["cn:<certificate CN>", "user:<name>"]`` -> ``access_control``: every session
  with this config drops incoming ``put``/``delete`` on ``impact/*/target`` and
  ``impact/*/command`` unless the link's peer is a commander (its client-certificate CN, proven by
  mutual TLS, or its user name, proven by user/password) or, with ``trust_loopback`` (default),
  a plain TCP link on the loopback interface: the nodes of this host, which relay a remote
  commander's targets to each other. Everything else (state, frames, subscriptions) passes.

Zenoh identifies a peer only on the side that *accepts* the link (the certificate it was shown
with mTLS, the user that logged in), so commanders must connect to the controller's host, never
the other way round; remote hosts run in ``mode = "client"``.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from impact_hal.errors import ConfigError
from impact_hal.transport.keys import PREFIX

__all__ = [
    "COMMAND_CHANNELS",
    "LOOPBACK_INTERFACES",
    "AuthConfig",
    "TlsConfig",
    "access_control",
    "check_security",
    "parse_commanders",
]

COMMAND_CHANNELS = ("target", "command")  # the keys that move the arm; everyone may subscribe to them
LOOPBACK_INTERFACES = ("lo", "lo0")  # Linux, macOS
TLS_KEYS = ("ca", "cert", "key", "mutual")
AUTH_KEYS = ("user", "password_file", "dictionary_file")
_COMMANDER_KINDS = {"cn": "cert_common_names", "user": "usernames"}


def _path(value: object, what: str) -> Path:
    if not isinstance(value, (str, os.PathLike)) or not str(value):
        raise ConfigError(f"{what} must be a file path, got {value!r}")
    return Path(value).expanduser().absolute()


def _read(path: Path, what: str, *, private: bool = False) -> str:
    """The text of `path`; one-line errors for a missing, unreadable or (if `private`) shared file."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ConfigError(f"{what}: no such file: {path}") from None
    except OSError as exc:
        raise ConfigError(f"{what}: cannot read {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{what}: not a regular file: {path}")
    if private and st.st_mode & 0o077:
        raise ConfigError(f"{what}: {path} is readable by other users (mode {st.st_mode & 0o777:o}): chmod 600 it")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what}: cannot read {path}: {exc}") from None


def _table(table: object, where: str, valid: Sequence[str]) -> Mapping[str, Any]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table with keys {list(valid)}")
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(valid)}")
    return table


@dataclass(frozen=True)
class TlsConfig:
    """PEM files of this host: the CA that signed every host's certificate, and this host's
    certificate and private key (used both to listen and to connect). `mutual` makes the
    listening side require and verify a client certificate, whose CN names a commander."""

    ca: Path
    cert: Path | None = None
    key: Path | None = None
    mutual: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "ca", _path(self.ca, "transport.tls.ca"))
        for name in ("cert", "key"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _path(getattr(self, name), f"transport.tls.{name}"))
        if not isinstance(self.mutual, bool):
            raise ConfigError(f"transport.tls.mutual must be true or false, got {self.mutual!r}")
        if (self.cert is None) != (self.key is None):
            raise ConfigError("transport.tls: give both `cert` and `key` (this host's certificate and its private key)")
        if self.mutual and self.cert is None:
            raise ConfigError("transport.tls: mutual = true needs this host's `cert` and `key`")
        if "BEGIN CERTIFICATE" not in _read(self.ca, "transport.tls.ca"):
            raise ConfigError(f"transport.tls.ca: {self.ca} is not a PEM certificate")
        if self.cert is not None and "BEGIN CERTIFICATE" not in _read(self.cert, "transport.tls.cert"):
            raise ConfigError(f"transport.tls.cert: {self.cert} is not a PEM certificate")
        if self.key is not None and "PRIVATE KEY" not in _read(self.key, "transport.tls.key", private=True):
            raise ConfigError(f"transport.tls.key: {self.key} is not a PEM private key")

    @classmethod
    def from_mapping(cls, table: object, where: str = "transport.tls") -> TlsConfig:
        t = _table(table, where, TLS_KEYS)
        if "ca" not in t:
            raise ConfigError(f"{where}: `ca` (the CA certificate that signed every host's certificate) is required")
        return cls(**t)

    def to_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ca": str(self.ca), "mutual": self.mutual}
        if self.cert is not None:
            out |= {"cert": str(self.cert), "key": str(self.key)}
        return out

    def settings(self) -> dict[str, Any]:
        """``transport/link/tls/*`` keys (file paths: Zenoh reads them when a TLS link opens)."""
        out: dict[str, Any] = {"root_ca_certificate": str(self.ca), "enable_mtls": self.mutual}
        if self.cert is not None:
            cert, key = str(self.cert), str(self.key)
            out |= {
                "listen_certificate": cert,
                "listen_private_key": key,
                "connect_certificate": cert,
                "connect_private_key": key,
            }
        return {f"transport/link/tls/{k}": v for k, v in out.items()}


def _dictionary_users(path: Path) -> tuple[str, ...]:
    """The users of a Zenoh ``user:password`` dictionary file, with Zenoh's format checks."""
    users = []
    for n, line in enumerate(_read(path, "transport.auth.dictionary_file", private=True).splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        user, sep, pwd = line.partition(":")
        if not sep or not user.strip() or not pwd.strip():
            raise ConfigError(f"transport.auth.dictionary_file: {path} line {n} is not `user:password`")
        users.append(user.strip())
    if not users:
        raise ConfigError(f"transport.auth.dictionary_file: {path} has no `user:password` line")
    return tuple(users)


@dataclass(frozen=True)
class AuthConfig:
    """Zenoh user/password authentication. `user` and `password_file` are what this node proves
    when it opens a link; `dictionary_file` (``user:password`` lines) is what it checks on the
    links it accepts. No password is ever given in the config itself."""

    user: str | None = None
    password_file: Path | None = None
    dictionary_file: Path | None = None

    def __post_init__(self) -> None:
        if self.user is not None and (not isinstance(self.user, str) or not self.user or ":" in self.user):
            raise ConfigError(f"transport.auth.user must be a non-empty name without ':', got {self.user!r}")
        for name in ("password_file", "dictionary_file"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _path(getattr(self, name), f"transport.auth.{name}"))
        if (self.user is None) != (self.password_file is None):
            raise ConfigError("transport.auth: give both `user` and `password_file` (or neither)")
        if self.user is None and self.dictionary_file is None:
            raise ConfigError("transport.auth: give `user` and `password_file`, `dictionary_file`, or both")
        if self.password_file is not None:
            self.password()  # fail at config time, not when the session opens
        if self.dictionary_file is not None:
            _dictionary_users(self.dictionary_file)

    @classmethod
    def from_mapping(cls, table: object, where: str = "transport.auth") -> AuthConfig:
        if isinstance(table, Mapping) and "password" in table:
            raise ConfigError(
                f"{where}: a password is not accepted in the config file: write it to a file only you can read "
                "(chmod 600) and give `password_file`"
            )
        return cls(**_table(table, where, AUTH_KEYS))

    def to_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.user is not None:
            out |= {"user": self.user, "password_file": str(self.password_file)}
        if self.dictionary_file is not None:
            out["dictionary_file"] = str(self.dictionary_file)
        return out

    @property
    def users(self) -> tuple[str, ...]:
        """The users of the dictionary file (none without one)."""
        return _dictionary_users(self.dictionary_file) if self.dictionary_file is not None else ()

    def password(self) -> str:
        """The password, read now from `password_file` (its first line; the file must be private)."""
        if self.password_file is None:
            raise ConfigError("transport.auth: no password_file")
        lines = _read(self.password_file, "transport.auth.password_file", private=True).splitlines()
        pwd = lines[0].strip() if lines else ""
        if not pwd:
            raise ConfigError(f"transport.auth.password_file: {self.password_file} is empty")
        return pwd

    def settings(self) -> dict[str, Any]:
        """``transport/auth/usrpwd/*`` keys without the password (`to_zenoh` adds it)."""
        out: dict[str, Any] = {}
        if self.user is not None:
            out["transport/auth/usrpwd/user"] = self.user
        if self.dictionary_file is not None:
            out["transport/auth/usrpwd/dictionary_file"] = str(self.dictionary_file)
        return out


def parse_commanders(value: object, where: str = "transport.commanders") -> tuple[str, ...]:
    """``["cn:<certificate CN>", "user:<name>", ...]`` checked and normalised (no duplicates)."""
    if isinstance(value, str) or not isinstance(value, Iterable):
        raise ConfigError(f'{where} must be a list like ["cn:teleop-host", "user:policy"]')
    out: list[str] = []
    for item in value:
        kind, sep, name = item.partition(":") if isinstance(item, str) else ("", "", "")
        if not sep or kind not in _COMMANDER_KINDS or not name.strip():
            raise ConfigError(
                f"{where}: {item!r} must be 'cn:<certificate common name>' or 'user:<user name>' "
                f"(kinds: {sorted(_COMMANDER_KINDS)})"
            )
        entry = f"{kind}:{name.strip()}"
        if entry not in out:
            out.append(entry)
    return tuple(out)


def check_security(
    mode: str,
    endpoints: Sequence[str],
    tls: TlsConfig | None,
    auth: AuthConfig | None,
    commanders: tuple[str, ...] | None,
) -> None:
    """Cross-key checks, so a secured graph that cannot connect or identify anyone fails at
    config time with the reason rather than at run time with retries in the log."""
    tls_eps = [ep for ep in endpoints if ep.startswith(("tls/", "quic/"))]
    if tls_eps and tls is None:
        raise ConfigError(f"transport: endpoint(s) {tls_eps} need a `tls` table (ca, cert, key)")
    if auth is not None and mode == "peer" and (auth.user is None or auth.dictionary_file is None):
        raise ConfigError(
            "transport.auth: in peer mode give `user`, `password_file` and `dictionary_file`: peers both open and "
            "accept links, and Zenoh checks a password only on the accepting side"
        )
    if auth is not None and mode == "peer" and auth.user not in auth.users:
        raise ConfigError(
            f"transport.auth: user {auth.user!r} is not in {auth.dictionary_file}: the other nodes of this host would "
            "refuse it"
        )
    for entry in commanders or ():
        kind = entry.partition(":")[0]
        if kind == "cn" and (tls is None or not tls.mutual):
            raise ConfigError(
                f"transport.commanders: {entry!r} needs `tls` with mutual = true (a client certificate's CN is "
                "known only with mutual TLS)"
            )
        if kind == "user" and (auth is None or auth.dictionary_file is None):
            raise ConfigError(f"transport.commanders: {entry!r} needs `auth.dictionary_file` to check user names")


def access_control(commanders: Sequence[str], trust_loopback: bool = True) -> dict[str, Any]:
    """Zenoh ``access_control``: incoming put/delete on the command keys only from `commanders`
    (and, with `trust_loopback`, from plain TCP on the loopback interface); all else allowed.

    Zenoh (1.x) evaluates each subject the link matches and allows a message if any of them
    allows it; a subject whose policy has a matching deny rule denies it. So "everyone" (the
    empty subject) gets the deny rule and each commander subject an allow rule.
    """
    keys = [f"{PREFIX}/*/{c}" for c in COMMAND_CHANNELS]
    msgs = ["put", "delete"]
    rules = [{"id": "command_deny", "messages": msgs, "flows": ["ingress"], "permission": "deny", "key_exprs": keys}]
    subjects: list[dict[str, Any]] = [{"id": "everyone"}]
    for kind, field_name in _COMMANDER_KINDS.items():
        names = [e.partition(":")[2] for e in commanders if e.startswith(f"{kind}:")]
        if names:
            subjects.append({"id": f"commanders_{kind}", field_name: names})
    if trust_loopback:
        subjects.append({"id": "this_host", "interfaces": list(LOOPBACK_INTERFACES), "link_protocols": ["tcp"]})
    policies = [{"id": "only_commanders", "rules": ["command_deny"], "subjects": ["everyone"]}]
    allowed = [s["id"] for s in subjects[1:]]
    if allowed:
        rules.append(
            {"id": "command_allow", "messages": msgs, "flows": ["ingress"], "permission": "allow", "key_exprs": keys}
        )
        policies.append({"id": "commanders", "rules": ["command_allow"], "subjects": allowed})
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
