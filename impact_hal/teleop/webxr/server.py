"""`WebXRTeleop`: the headset page's server, a `VRStreamTeleop` that also serves the page.

One port, one origin, over TLS (`certs.ensure_certificate`):

- ``GET /`` and the page's assets (``static/``, shipped as package data): the WebXR page;
- ``/ws/pose`` (WebSocket): the page's controller stream, exactly `VRStreamTeleop`'s JSON
  message (docs/teleop.md), validated and kept by the parent class. One sender at a time: a new
  pose connection takes over and the previous one is closed (code 1008), so a reloaded page
  never fights its own stale connection;
- ``/ws/feed`` (WebSocket): what the page shows. Server -> page: JSON text messages
  (`publish`, the ``feed`` message of docs/teleop.md) and binary camera frames (`publish_frame`:
  `FRAME_HEADER` then one JPEG). Page -> server: small JSON control messages (``panel``,
  ``calibrate``), handed to `on_control`. Each feed client has a sender thread with one slot
  per kind (newest wins), so a slow page skips frames instead of queueing them.

Both WebSocket paths need the session's `token` (``?token=...``, printed with the page's
address) and, when the client sends an ``Origin`` (every browser does), the page's own origin:
another site open in the headset's browser cannot drive the robot.

The device is a `ScreenDevice` (`clutch`, `pending_end`, `bindings`), so the teleop node draws
its terminal screen for it as for the keyboard.
"""

from __future__ import annotations

import hmac
import http
import json
import logging
import socket
import ssl
import struct
import threading
import time
import urllib.parse
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from email.utils import formatdate
from importlib import resources
from typing import Any

from impact_hal.errors import DeviceNotFoundError
from impact_hal.teleop.keymap import KeyBinding
from impact_hal.teleop.vr_stream import MAX_MESSAGE_BYTES, VRStreamTeleop
from impact_hal.teleop.webxr.certs import Certificate

__all__ = ["FEED_PATH", "FRAME_HEADER", "FRAME_MAGIC", "POSE_PATH", "FeedStats", "WebXRTeleop", "page_files"]

log = logging.getLogger(__name__)

POSE_PATH = "/ws/pose"
FEED_PATH = "/ws/feed"
FRAME_MAGIC = b"IMJ1"
# magic, frame counter, frame stamp (backend clock, s), server send time (UNIX s), then the JPEG
FRAME_HEADER = struct.Struct("<4sIdd")
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
# the page loads nothing from elsewhere (no CDN: the headset may reach only this server)
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


def page_files() -> dict[str, tuple[bytes, str]]:
    """The page's assets (``static/``): URL path -> (bytes, content type); ``/`` is index.html."""
    root = resources.files("impact_hal.teleop.webxr") / "static"
    out: dict[str, tuple[bytes, str]] = {}
    for item in root.iterdir():
        suffix = "." + item.name.rsplit(".", 1)[-1] if "." in item.name else ""
        if item.is_file() and suffix in CONTENT_TYPES:
            out["/" + item.name] = (item.read_bytes(), CONTENT_TYPES[suffix])
    if "/index.html" not in out:
        raise DeviceNotFoundError(f"the teleop page's assets are missing from {root} (a broken install?)")
    out["/"] = out["/index.html"]
    return out


@dataclass(frozen=True)
class FeedStats:
    """Feed counters: clients now, texts and frames sent, control messages taken and dropped."""

    clients: int = 0
    texts: int = 0
    frames: int = 0
    controls: int = 0
    controls_dropped: int = 0
    rejected: int = 0  # WebSocket handshakes refused (token, origin)
    last_error: str = ""


class _FeedClient:
    """One feed connection's sender: the newest text and the newest frame, sent in that order."""

    def __init__(self, connection: Any, count: Callable[..., None]) -> None:
        self.connection = connection
        self._count = count
        self._cond = threading.Condition()
        self._text: str | None = None
        self._frame: bytes | None = None
        self.closed = False
        self.wants_frames = True  # the page shows its camera panel (its ``panel`` control message)
        self._thread = threading.Thread(target=self._run, name="webxr-feed-send", daemon=True)
        self._thread.start()

    def offer(self, text: str | None = None, frame: bytes | None = None) -> None:
        with self._cond:
            if text is not None:
                self._text = text
            if frame is not None:
                self._frame = frame
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self.closed and self._text is None and self._frame is None:
                    self._cond.wait(1.0)
                if self.closed:
                    return
                text, frame, self._text, self._frame = self._text, self._frame, None, None
            try:
                if text is not None:
                    self.connection.send(text)
                    self._count(texts=1)
                if frame is not None:
                    self.connection.send(frame)
                    self._count(frames=1)
            except Exception:  # the page went away: its handler thread ends the client
                self.close()
                return


class WebXRTeleop(VRStreamTeleop):
    """The page's HTTPS + WebSocket server and the operator's `TeleopDevice` (module doc).

    Args:
        certificate: TLS certificate and key; None serves plain HTTP (only for a loopback test
            client: a headset's browser runs WebXR only over HTTPS or on its own loopback).
        host, port: where to listen (port 0 picks a free one, see `port`).
        token: what ``?token=`` must say on the WebSocket paths (empty: no token needed).
        max_age: `VRStreamTeleop.max_age`, the clutch reads released when the stream is older.
        on_control: called with each page control message (a dict with a string ``type``), on
            the feed connection's thread.
    """

    backend = "webxr"

    def __init__(
        self,
        certificate: Certificate | None,
        host: str = "127.0.0.1",
        port: int = 8443,
        *,
        token: str = "",
        max_age: float | None = 0.25,
        on_control: Callable[[dict[str, Any]], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(host, port, max_age=max_age, clock=clock)
        self.certificate = certificate
        self.token = token
        self.on_control = on_control
        self._web_port = int(port)
        self._web_server: Any = None
        self._web_thread: threading.Thread | None = None
        self._files: dict[str, tuple[bytes, str]] = {}
        self._feed_lock = threading.Lock()
        self._feeds: list[_FeedClient] = []
        self._feed_stats = FeedStats()
        self._pose_connection: Any = None

    # ---------------------------------------------------------------- queries

    @property
    def port(self) -> int:
        return self._web_port

    @property
    def scheme(self) -> str:
        return "https" if self.certificate is not None else "http"

    @property
    def feed_stats(self) -> FeedStats:
        with self._feed_lock:
            return replace(self._feed_stats, clients=len(self._feeds))

    def url(self, host: str | None = None) -> str:
        """The page's address on `host` (default: the one it listens on; loopback for 0.0.0.0)."""
        h = host or ("127.0.0.1" if self.host in ("0.0.0.0", "") else "::1" if self.host == "::" else self.host)
        h = f"[{h}]" if ":" in h else h
        query = f"?token={urllib.parse.quote(self.token)}" if self.token else ""
        return f"{self.scheme}://{h}:{self.port}/{query}"

    # ---------------------------------------------------------------- ScreenDevice (the node's terminal screen)

    @property
    def clutch(self) -> bool:
        """The grip button as last streamed (released when the stream is stale or gone)."""
        with self._lock:
            sample = self._latest
            fresh = self.max_age is None or self._clock() - self._received_at <= self.max_age
        return bool(sample is not None and sample.clutch and fresh)

    @property
    def pending_end(self) -> None:
        """No confirmation step: A and B end the episode on one press, as in the paper."""
        return None

    def bindings(self) -> tuple[KeyBinding, ...]:
        """The controller's buttons, as the teleop screen and docs/teleop.md list them."""
        return (
            KeyBinding("grip (hold)", "clutch: the robot follows the controller while held"),
            KeyBinding("trigger", "gripper aperture: released open, pulled closed"),
            KeyBinding("A", "end the episode and KEEP it"),
            KeyBinding("B", "end the episode and DROP it"),
            KeyBinding("thumbstick press", "wrist-camera panel on / off"),
            KeyBinding("thumbstick hold 1.5 s", "calibrate: controller tip on the gripper's fingertips"),
        )

    # ---------------------------------------------------------------- feed

    def publish(self, message: Mapping[str, Any]) -> None:
        """Send one JSON message to every feed client (each keeps only the newest)."""
        text = json.dumps(message, separators=(",", ":"), allow_nan=False)
        for client in self._feed_clients():
            client.offer(text=text)

    def publish_frame(self, jpeg: bytes, seq: int, stamp: float) -> None:
        """Send one camera frame (`FRAME_HEADER` + JPEG) to every feed client that shows its
        camera panel (newest wins)."""
        payload = FRAME_HEADER.pack(FRAME_MAGIC, seq & 0xFFFFFFFF, float(stamp), time.time()) + jpeg
        for client in self._feed_clients():
            if client.wants_frames:
                client.offer(frame=payload)

    @property
    def frames_wanted(self) -> bool:
        """Whether any connected page shows its camera panel (else no frame is worth encoding)."""
        return any(c.wants_frames for c in self._feed_clients())

    def _feed_clients(self) -> list[_FeedClient]:
        with self._feed_lock:
            return [c for c in self._feeds if not c.closed]

    def _feed_count(self, **delta: int) -> None:
        with self._feed_lock:
            s = self._feed_stats
            self._feed_stats = replace(s, **{k: getattr(s, k) + v for k, v in delta.items()})

    # ---------------------------------------------------------------- lifecycle

    def _connect(self) -> None:
        try:
            from websockets.sync.server import serve
        except ImportError:
            raise DeviceNotFoundError("the teleop page needs the websockets package: pip install websockets") from None
        self._reset()
        self._files = page_files()
        context = None
        if self.certificate is not None:
            context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            context.minimum_version = ssl.TLSVersion.TLSv1_2
            try:
                context.load_cert_chain(str(self.certificate.cert), str(self.certificate.key))
            except (OSError, ssl.SSLError) as exc:
                cert = self.certificate.cert
                raise DeviceNotFoundError(f"cannot load the page's certificate {cert}: {exc}") from None
        try:
            sock = socket.create_server((self.host, self._web_port), family=_family(self.host), reuse_port=False)
        except OSError as exc:
            raise DeviceNotFoundError(f"teleop page: cannot listen on {self.host}:{self._web_port}: {exc}") from None
        self._web_port = int(sock.getsockname()[1])
        quiet = logging.getLogger("impact_hal.teleop.webxr.websockets")
        quiet.setLevel(logging.CRITICAL)  # a browser refusing the self-signed certificate is not an error here
        self._web_server = serve(
            self._handle,
            sock=sock,
            ssl=context,
            process_request=self._process_request,
            max_size=MAX_MESSAGE_BYTES,
            compression=None,
            logger=quiet,
        )
        self._web_thread = threading.Thread(target=self._web_server.serve_forever, name="webxr-server", daemon=True)
        self._web_thread.start()

    def _disconnect(self) -> None:
        server, thread = self._web_server, self._web_thread
        self._web_server = self._web_thread = None
        for client in self._feed_clients():
            client.close()
        if server is not None:
            server.shutdown()
        if thread is not None:
            thread.join(timeout=5.0)

    # ---------------------------------------------------------------- HTTP side

    def _process_request(self, connection: Any, request: Any) -> Any:
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        url = urllib.parse.urlsplit(request.path)
        if request.headers.get("Upgrade", "").lower() == "websocket":
            if url.path not in (POSE_PATH, FEED_PATH):
                return connection.respond(http.HTTPStatus.NOT_FOUND, "no such WebSocket\n")
            refusal = self._refusal(url.query, request.headers)
            if refusal:
                self._feed_count(rejected=1)
                with self._feed_lock:
                    self._feed_stats = replace(self._feed_stats, last_error=refusal)
                return connection.respond(http.HTTPStatus.FORBIDDEN, refusal + "\n")
            return None
        found = self._files.get(url.path)
        if found is None:
            return connection.respond(http.HTTPStatus.NOT_FOUND, "not found\n")
        body, ctype = found
        headers = Headers(
            [
                ("Date", formatdate(usegmt=True)),
                ("Connection", "close"),
                ("Content-Length", str(len(body))),
                ("Content-Type", ctype),
                ("Cache-Control", "no-store"),
                ("Content-Security-Policy", CSP),
                ("X-Content-Type-Options", "nosniff"),
                ("Referrer-Policy", "no-referrer"),
            ]
        )
        return Response(200, "OK", headers, body)

    def _refusal(self, query: str, headers: Any) -> str:
        """Why a WebSocket handshake is refused ("" if it is not)."""
        if self.token:
            given = urllib.parse.parse_qs(query).get("token", [""])[0]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return "wrong or missing token: open the address the teleop command printed"
        origin = headers.get("Origin")
        host = headers.get("Host", "")
        if origin is not None and origin != f"{self.scheme}://{host}":
            return f"origin {origin!r} is not this page's"
        return ""

    def _handle(self, connection: Any) -> None:
        path = urllib.parse.urlsplit(connection.request.path).path
        if path == POSE_PATH:
            with self._feed_lock:
                previous, self._pose_connection = self._pose_connection, connection
            if previous is not None:
                previous.close(1008, "another page took over the controller stream")
            try:
                super()._handle(connection)
            finally:
                with self._feed_lock:
                    if self._pose_connection is connection:
                        self._pose_connection = None
            return
        self._handle_feed(connection)

    def _handle_feed(self, connection: Any) -> None:
        client = _FeedClient(connection, self._feed_count)
        with self._feed_lock:
            self._feeds.append(client)
        try:
            for message in connection:
                self._control(message, client)
        except Exception as exc:  # a broken page must not kill the server thread
            with self._feed_lock:
                self._feed_stats = replace(self._feed_stats, last_error=f"feed connection error: {exc}")
        finally:
            client.close()
            with self._feed_lock:
                self._feeds = [c for c in self._feeds if c is not client]

    def _control(self, message: str | bytes, client: _FeedClient) -> None:
        """A page's control message: ``panel`` is this connection's own (frames or not); the
        others go to `on_control`. A malformed one is dropped and counted."""
        try:
            msg = json.loads(message) if isinstance(message, str) else None
        except json.JSONDecodeError:
            msg = None
        error = ""
        if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
            error = "a control message must be a JSON object with a string 'type'"
        elif msg["type"] == "panel":
            if isinstance(msg.get("visible"), bool):
                client.wants_frames = msg["visible"]
            else:
                error = f"panel: 'visible' must be true or false, got {msg.get('visible')!r}"
        elif self.on_control is not None:
            try:
                self.on_control(msg)
            except Exception as exc:  # a bad control message is dropped, never fatal
                error = f"control {msg['type']!r}: {exc}"
        if error:
            self._feed_count(controls_dropped=1)
            with self._feed_lock:
                self._feed_stats = replace(self._feed_stats, last_error=error)
        else:
            self._feed_count(controls=1)


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET
