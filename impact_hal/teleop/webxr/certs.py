"""The teleop page's TLS certificate: self-signed, made once with the ``openssl`` CLI, kept in
the user's config directory.

WebXR runs only in a secure context, so the headset must load the page over HTTPS. There is
no certificate authority on a lab LAN, so the server makes a self-signed certificate on first
use (``openssl req -x509``, an EC P-256 key, one year), valid for ``localhost``, ``127.0.0.1``
and the host names / addresses the server is asked to answer on, and keeps it in
``$XDG_CONFIG_HOME/impact_hal/webxr/`` (``~/.config/impact_hal/webxr/`` by default). The next
run reuses it while it is valid for more than a day and covers the requested names; otherwise a
new one replaces it (the headset then asks once more to accept it). The SHA-256 fingerprint is
printed, so the operator can compare it with what the headset's browser shows.

``cryptography`` is not a dependency, hence the CLI; without ``openssl`` on the PATH,
`ensure_certificate` raises one `ConfigError` line saying how to install it.
"""

from __future__ import annotations

import base64
import hashlib
import ipaddress
import json
import os
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from impact_hal.errors import ConfigError

__all__ = ["Certificate", "config_dir", "ensure_certificate", "fingerprint"]

CERT_NAME, KEY_NAME, NAMES_NAME = "cert.pem", "key.pem", "names.json"
DAYS = 365
RENEW_BEFORE_S = 86400  # a certificate expiring within a day is replaced
BASE_NAMES = ("localhost", "127.0.0.1", "::1")


def config_dir() -> Path:
    """``$XDG_CONFIG_HOME/impact_hal`` (``~/.config/impact_hal`` when unset)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "impact_hal"


@dataclass(frozen=True)
class Certificate:
    """A certificate and its key on disk, the names it is valid for, its SHA-256 fingerprint
    (hex pairs with colons, as browsers show it) and whether this call made it."""

    cert: Path
    key: Path
    names: tuple[str, ...]
    fingerprint: str
    created: bool


def fingerprint(pem: str) -> str:
    """SHA-256 of the certificate's DER bytes, as ``AB:CD:...``."""
    body = "".join(line for line in pem.splitlines() if line and not line.startswith("-----"))
    digest = hashlib.sha256(base64.b64decode(body)).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


def _san(name: str) -> str:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return f"DNS:{name}"
    return f"IP:{name}"


def _openssl() -> str:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError(
            "the teleop page needs a TLS certificate, made with the openssl command, which is not installed "
            "(apt install openssl)"
        )
    return exe


def _valid(exe: str, cert: Path, key: Path, names_file: Path, names: Sequence[str]) -> bool:
    if not (cert.is_file() and key.is_file() and names_file.is_file()):
        return False
    try:
        have = set(json.loads(names_file.read_text(encoding="utf-8")))
    except (OSError, ValueError, TypeError):
        return False
    if not set(names) <= have:
        return False
    check = subprocess.run(
        [exe, "x509", "-in", str(cert), "-noout", "-checkend", str(RENEW_BEFORE_S)], capture_output=True, check=False
    )
    return check.returncode == 0


def ensure_certificate(directory: Path | None = None, hosts: Sequence[str] = ()) -> Certificate:
    """The certificate in `directory` (default ``config_dir()/webxr``), made or remade when it
    is missing, expires within a day or does not cover `hosts` (see the module doc)."""
    exe = _openssl()
    folder = Path(directory) if directory is not None else config_dir() / "webxr"
    names = tuple(dict.fromkeys([*BASE_NAMES, *(h for h in hosts if h and h not in ("0.0.0.0", "::"))]))
    cert, key, names_file = folder / CERT_NAME, folder / KEY_NAME, folder / NAMES_NAME
    created = False
    if not _valid(exe, cert, key, names_file, names):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            os.chmod(folder, 0o700)
        except OSError as exc:
            raise ConfigError(f"cannot create the certificate folder {folder}: {exc}") from None
        san = ",".join(_san(n) for n in names)
        cmd = [
            exe, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", str(key), "-out", str(cert), "-days", str(DAYS), "-subj", "/CN=impact_hal teleop",
            "-addext", f"subjectAltName={san}", "-addext", "basicConstraints=critical,CA:FALSE",
            "-addext", "extendedKeyUsage=serverAuth",
        ]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise ConfigError(f"openssl could not make the teleop page's certificate in {folder}: {last}")
        key.chmod(0o600)
        names_file.write_text(json.dumps(list(names)), encoding="utf-8")
        created = True
    return Certificate(cert, key, names, fingerprint(cert.read_text(encoding="ascii")), created)
