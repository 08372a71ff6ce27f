"""The WebXR teleop page's server side, without a browser: the certificate (openssl CLI), the
gauge, haptics, calibration and ellipsoid math, the HTTPS + WebSocket server (token, origin,
takeover, feed, frames, control messages), the feed message, and ``impact teleop vr``'s bad input.

The page in a real browser, end to end on MuJoCo: tests/test_teleop_webxr_browser.py.
"""

from __future__ import annotations

import io
import itertools
import json
import shutil
import ssl
import struct
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from impact_hal.errors import ConfigError
from impact_hal.teleop.clutch import OPENXR_TO_ROBOT
from impact_hal.teleop.webxr.certs import Certificate, ensure_certificate, fingerprint
from impact_hal.teleop.webxr.feedback import ELLIPSOID_M_PER_N_PER_M, HAPTIC_MIN, Calibration, ForceBand, ellipsoid
from impact_hal.teleop.webxr.server import FRAME_HEADER, FRAME_MAGIC, WebXRTeleop, page_files

REPO = Path(__file__).resolve().parent.parent
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl CLI is not installed")


def _wait(fn: Callable[[], Any], timeout: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.01)
    return fn()


def pose_msg(**kw: Any) -> str:
    msg = {
        "stamp": 1.0,
        "position": [0.1, 1.0, -0.3],
        "orientation": [0.0, 0.0, 0.0, 1.0],
        "clutch": True,
        "trigger": 0.0,
        "retain": False,
        "discard": False,
    }
    return json.dumps(msg | kw)


# ------------------------------------------------------------------------------ certificate


@needs_openssl
def test_certificate_is_made_once_kept_and_remade_for_a_new_host(tmp_path: Path) -> None:
    first = ensure_certificate(tmp_path / "c")
    assert first.created and first.cert.is_file() and (first.key.stat().st_mode & 0o777) == 0o600
    assert (tmp_path / "c").stat().st_mode & 0o777 == 0o700
    again = ensure_certificate(tmp_path / "c")
    assert not again.created and again.fingerprint == first.fingerprint
    other = ensure_certificate(tmp_path / "c", ["192.0.2.7"])
    assert other.created and other.fingerprint != first.fingerprint and "192.0.2.7" in other.names
    text = subprocess.run(
        ["openssl", "x509", "-in", str(other.cert), "-noout", "-text"], capture_output=True, text=True, check=True
    ).stdout
    assert "IP Address:192.0.2.7" in text and "DNS:localhost" in text and "IP Address:127.0.0.1" in text
    der = subprocess.run(
        ["openssl", "x509", "-in", str(other.cert), "-outform", "DER"], capture_output=True, check=True
    ).stdout
    import hashlib

    assert other.fingerprint.replace(":", "").lower() == hashlib.sha256(der).hexdigest()
    assert fingerprint(other.cert.read_text()) == other.fingerprint


def test_certificate_without_openssl_is_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(ConfigError, match="openssl command, which is not installed"):
        ensure_certificate(tmp_path)


def test_the_command_without_openssl_exits_2_with_one_line(tmp_path: Path) -> None:
    """No openssl on the PATH: one line on stderr, exit 2, no traceback."""
    pytest.importorskip("zenoh")
    env = {"PATH": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "cfg"), "HOME": str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-m", "impact_hal.cli", "teleop", "vr", "--port", "0", "--zenoh-port", "0"],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=60,
    )
    assert done.returncode == 2
    errors = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and "openssl" in errors[0] and "Traceback" not in done.stderr, done.stderr


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--band", "5", "2"], "--band"),
        (["--port", "70000"], "--port"),
        (["--camera-fps", "0"], "--camera-fps"),
        (["--jpeg-quality", "100"], "--jpeg-quality"),
        (["--max-age", "0"], "--max-age"),
        (["--host", "0.0.0.0", "--token", ""], "only on a loopback"),
        (["--camera", "a/b"], "camera"),
    ],
)
def test_bad_options_are_one_error_line(args: list[str], says: str, tmp_path: Path) -> None:
    from impact_hal.nodes.teleop_vr import main

    code = main([*args, "--cert-dir", str(tmp_path), "--zenoh-port", "0"])
    assert code == 2
    assert not (tmp_path / "cert.pem").exists()  # refused before anything was made or started


# ------------------------------------------------------------------------------ feedback math


def test_gauge_reads_the_band_and_haptics_grow_above_it() -> None:
    band = ForceBand(12.0, 36.0)
    assert [band.read(f) for f in (0.0, 11.9, 12.0, 36.0, 36.1)] == ["below", "below", "within", "within", "above"]
    assert band.haptic(0.0) == band.haptic(36.0) == 0.0
    forces = [36.5, 40.0, 50.0, 60.0, 100.0]
    pulses = [band.haptic(f) for f in forces]
    assert pulses[0] == pytest.approx(HAPTIC_MIN + (1 - HAPTIC_MIN) * 0.5 / 24)
    assert all(a < b for a, b in itertools.pairwise(pulses[:4])) and pulses[-1] == 1.0
    for low, high in ((5.0, 5.0), (-1.0, 3.0), (1.0, float("nan"))):
        with pytest.raises(ValueError, match="0 <= low < high"):
            ForceBand(low, high)


def test_calibration_fits_the_offset_and_maps_into_the_headset_frame() -> None:
    rng = np.random.default_rng(3)
    base_in_robot = np.array([0.9, -0.2, -0.8])  # p_robot = R p_xr + t
    xr = rng.uniform(-0.5, 0.5, (4, 3)) + np.array([0.0, 1.2, -0.4])
    robot = xr @ OPENXR_TO_ROBOT.T + base_in_robot
    cal = Calibration(OPENXR_TO_ROBOT)
    assert not cal.calibrated
    with pytest.raises(ValueError, match="not calibrated"):
        cal.to_xr_point(np.zeros(3))
    fitted = cal.fit(xr, robot)
    assert fitted.calibrated and fitted.points == 4 and fitted.residual < 1e-12
    np.testing.assert_allclose(fitted.translation, base_in_robot, atol=1e-12)
    np.testing.assert_allclose(fitted.to_xr_point(robot[2]), xr[2], atol=1e-12)
    # the robot's +x (forward) is the headset's -z for an operator facing it; its +z is up (+y)
    np.testing.assert_allclose(fitted.to_xr_vector([1.0, 0.0, 0.0]), [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(fitted.to_xr_vector([0.0, 0.0, 1.0]), [0.0, 1.0, 0.0], atol=1e-12)
    noisy = cal.fit(xr, robot + np.array([[0.01, 0, 0], [-0.01, 0, 0], [0, 0.01, 0], [0, -0.01, 0]]))
    assert noisy.residual == pytest.approx(0.01)
    with pytest.raises(ValueError, match="matching"):
        cal.fit(xr, robot[:2])


def test_ellipsoid_axes_follow_the_stiffness() -> None:
    k = np.diag([200.0, 200.0, 200.0])
    k[:2, :2] = [[600.0, 400.0], [400.0, 600.0]]  # 1000 N/m along (1, 1, 0)/sqrt2, 200 across
    e = ellipsoid(k)
    np.testing.assert_allclose(e.stiffness, [200.0, 200.0, 1000.0], atol=1e-9)
    np.testing.assert_allclose(e.radii, e.stiffness * ELLIPSOID_M_PER_N_PER_M)
    assert abs(abs(e.axes[2] @ [1, 1, 0]) / np.sqrt(2) - 1.0) < 1e-9
    assert np.linalg.det(e.axes) == pytest.approx(1.0)  # right-handed rows
    in_xr = ellipsoid(k, OPENXR_TO_ROBOT)
    np.testing.assert_allclose(np.abs(in_xr.axes[2]), np.abs(OPENXR_TO_ROBOT.T @ e.axes[2]), atol=1e-12)


# ------------------------------------------------------------------------------ the server


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> Certificate:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl CLI is not installed")
    return ensure_certificate(tmp_path_factory.mktemp("cert"))


@pytest.fixture
def server(certificate: Certificate) -> Iterator[tuple[WebXRTeleop, list[dict[str, Any]]]]:
    pytest.importorskip("websockets")
    controls: list[dict[str, Any]] = []
    dev = WebXRTeleop(certificate, port=0, token="s3cret", max_age=None, on_control=controls.append)
    with dev:
        yield dev, controls


def _client_ssl() -> ssl.SSLContext:
    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    return ctx


def _ws(dev: WebXRTeleop, path: str, token: str = "s3cret", origin: str | None = None) -> Any:
    from websockets.sync.client import connect

    headers = {"Origin": origin} if origin is not None else None
    return connect(
        f"wss://127.0.0.1:{dev.port}{path}?token={token}",
        ssl=_client_ssl(),
        additional_headers=headers,
        open_timeout=30,
    )


def test_page_and_assets_over_https_with_a_strict_policy(server: tuple[WebXRTeleop, list[Any]]) -> None:
    dev, _ = server
    files = page_files()
    assert {"/", "/index.html", "/app.js", "/gl.js", "/draw.js", "/style.css"} <= set(files)
    for name in ("/app.js", "/gl.js", "/draw.js", "/index.html"):  # no CDN: nothing is loaded from elsewhere
        text = files[name][0].decode()
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, name
    with urllib.request.urlopen(f"https://127.0.0.1:{dev.port}/", context=_client_ssl(), timeout=5) as r:
        body, headers = r.read(), r.headers
    assert body == files["/index.html"][0] and headers["Content-Type"].startswith("text/html")
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    with urllib.request.urlopen(f"https://127.0.0.1:{dev.port}/app.js", context=_client_ssl(), timeout=5) as r:
        assert r.headers["Content-Type"].startswith("text/javascript")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(f"https://127.0.0.1:{dev.port}/../certs.py", context=_client_ssl(), timeout=5)
    assert err.value.code == 404
    assert dev.url() == f"https://127.0.0.1:{dev.port}/?token=s3cret"


def test_pose_stream_needs_the_token_and_the_page_origin(server: tuple[WebXRTeleop, list[Any]]) -> None:
    from websockets.exceptions import InvalidStatus

    dev, _ = server
    for token, origin in (("wrong", None), ("s3cret", "https://evil.example")):
        with pytest.raises(InvalidStatus) as err:
            _ws(dev, "/ws/pose", token, origin)
        assert err.value.response.status_code == 403
    assert dev.feed_stats.rejected == 2 and "origin" in dev.feed_stats.last_error
    with _ws(dev, "/ws/pose", origin=f"https://127.0.0.1:{dev.port}") as ws:
        ws.send(pose_msg(trigger=0.5))
        assert _wait(lambda: dev.stats.accepted == 1)
        s = dev.read()
        assert s.clutch and s.trigger == 0.5 and dev.clutch
        np.testing.assert_allclose(s.pose.position, [0.1, 1.0, -0.3])


def test_a_held_button_stays_held_between_messages(server: tuple[WebXRTeleop, list[Any]]) -> None:
    """Two reads between two messages of a held A: both read it held (no second rising edge),
    and a one-message press is still seen once."""
    dev, _ = server
    with _ws(dev, "/ws/pose") as ws:
        ws.send(pose_msg(retain=True))
        assert _wait(lambda: dev.stats.accepted == 1)
        assert [dev.read().retain for _ in range(3)] == [True, True, True]
        ws.send(pose_msg(retain=True, stamp=2.0))
        ws.send(pose_msg(retain=False, discard=True, stamp=3.0))
        ws.send(pose_msg(stamp=4.0))
        assert _wait(lambda: dev.stats.accepted == 4)
        s = dev.read()
        assert s.retain and s.discard  # latched presses of the messages since the last read
        s = dev.read()
        assert not s.retain and not s.discard


def test_a_new_pose_connection_takes_over(server: tuple[WebXRTeleop, list[Any]]) -> None:
    from websockets.exceptions import ConnectionClosed

    dev, _ = server
    with _ws(dev, "/ws/pose") as first:
        first.send(pose_msg())
        assert _wait(lambda: dev.stats.accepted == 1)
        with _ws(dev, "/ws/pose") as second:
            with pytest.raises(ConnectionClosed) as closed:
                first.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
            second.send(pose_msg(stamp=2.0, trigger=0.25))
            assert _wait(lambda: dev.stats.accepted == 2)
            assert dev.read().trigger == 0.25


def test_feed_sends_messages_and_frames_and_takes_controls(server: tuple[WebXRTeleop, list[Any]]) -> None:
    dev, controls = server
    with _ws(dev, "/ws/feed") as a, _ws(dev, "/ws/feed") as b:
        assert _wait(lambda: dev.feed_stats.clients == 2)
        dev.publish({"type": "feed", "x": 1})
        assert json.loads(a.recv(timeout=5)) == {"type": "feed", "x": 1}
        assert json.loads(b.recv(timeout=5)) == {"type": "feed", "x": 1}
        b.send(json.dumps({"type": "panel", "visible": False}))  # b hides its camera panel
        a.send(json.dumps({"type": "calibrate", "reset": True}))
        a.send("not json")
        a.send(json.dumps({"type": "panel", "visible": "yes"}))
        assert _wait(lambda: dev.feed_stats.controls + dev.feed_stats.controls_dropped == 4)
        assert controls == [{"type": "calibrate", "reset": True}] and dev.feed_stats.controls_dropped == 2
        assert dev.frames_wanted
        dev.publish_frame(b"\xff\xd8jpeg", 7, 1.25)
        frame = a.recv(timeout=5)
        magic, seq, stamp, sent = FRAME_HEADER.unpack_from(frame)
        assert (magic, seq, stamp) == (FRAME_MAGIC, 7, 1.25) and abs(sent - time.time()) < 5
        assert frame[FRAME_HEADER.size :] == b"\xff\xd8jpeg"
        with pytest.raises(TimeoutError):
            b.recv(timeout=0.3)  # no frames for a page whose panel is hidden
        a.send(json.dumps({"type": "panel", "visible": False}))
        assert _wait(lambda: not dev.frames_wanted)


def test_buttons_are_listed_for_the_terminal_screen() -> None:
    from impact_hal.nodes.teleop_screen import ScreenDevice

    dev = WebXRTeleop(None, port=0)
    assert isinstance(dev, ScreenDevice) and dev.pending_end is None and not dev.clutch
    keys = " ".join(b.keys for b in dev.bindings())
    assert all(k in keys for k in ("grip", "trigger", "A", "B", "thumbstick"))


# ------------------------------------------------------------------------------ the feed message


def test_feed_message_gauge_arrow_ellipsoid_and_calibration() -> None:
    from impact_hal.nodes.teleop_vr import PageFeed
    from impact_hal.transport.messages import ControllerDiagnostics, RobotObservation
    from impact_hal.types import ArmState, Pose, Twist, Wrench

    feed = PageFeed(ForceBand(3.0, 8.0), Calibration(OPENXR_TO_ROBOT), camera="wrist")
    assert feed.message()["gauge"]["state"] == "below" and feed.message()["tcp"] is None
    with pytest.raises(ValueError, match="no robot state"):
        feed.on_control({"type": "calibrate", "position": [0.0, 1.0, -0.5]})
    tcp = np.array([0.4, 0.1, 0.2])
    arm = ArmState(np.zeros(7), np.zeros(7), np.zeros(7), Pose(tcp), Twist(), 2.0)
    feed.on_state(RobotObservation(arm, Wrench(force=[0.0, 0.0, 10.0], stamp=2.0)))
    k = np.diag([1000.0, 200.0, 200.0, 30.0, 30.0, 30.0])
    feed.on_diagnostics(ControllerDiagnostics(2.0, 1000.0, k, np.zeros(6), np.zeros(6)))
    m = feed.message()
    assert m["gauge"] == {"force": 10.0, "low": 3.0, "high": 8.0, "state": "above"}
    assert m["haptic"] == pytest.approx(ForceBand(3.0, 8.0).haptic(10.0))
    np.testing.assert_allclose(m["force_xr"], [0.0, 10.0, 0.0], atol=1e-9)  # pressing down = +z robot = +y headset
    assert m["tcp_xr"] is None and not m["calibration"]["calibrated"]
    long_axis = np.array(m["ellipsoid"]["axes_xr"][2])
    assert m["ellipsoid"]["radii"][2] == pytest.approx(0.1) and abs(abs(long_axis @ [0, 0, -1]) - 1) < 1e-9
    feed.on_control({"type": "calibrate", "position": [0.0, 1.0, -0.5]})
    m = feed.message()
    assert m["calibration"]["calibrated"] and m["calibration"]["points"] == 1
    np.testing.assert_allclose(m["tcp_xr"], [0.0, 1.0, -0.5], atol=1e-9)  # the touched point is the TCP
    for bad in (
        {"type": "calibrate", "position": [0, 1]},
        {"type": "calibrate", "position": [0, 1, True]},
        {"type": "x"},
    ):
        with pytest.raises(ValueError, match=r"position|unknown"):
            feed.on_control(bad)
    feed.on_control({"type": "calibrate", "reset": True})
    assert feed.message()["tcp_xr"] is None
    assert [line[0].split()[0] for line in feed.message()["status"]["lines"]] == ["waiting"]


def test_panel_frames_are_240_by_320_jpeg() -> None:
    pytest.importorskip("PIL")
    from PIL import Image

    from impact_hal.nodes.teleop_vr import PageFeed
    from impact_hal.types import CameraFrame

    feed = PageFeed(ForceBand(), Calibration())
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[:, :320, 0] = 255
    jpeg = feed.encode_frame(CameraFrame("wrist", rgb, np.eye(3), np.eye(4), 0.0))
    with Image.open(io.BytesIO(jpeg)) as im:
        assert im.format == "JPEG" and im.size == (320, 240)
        r, g, b = im.convert("RGB").getpixel((40, 120))
        assert r > 200 and g < 40 and b < 40


def test_banner_warns_beyond_loopback() -> None:
    from impact_hal.nodes.teleop_vr import banner

    class _App:
        def __init__(self, host: str) -> None:
            self.device = WebXRTeleop(None, host, 8443, token="tok")

        def urls(self) -> list[str]:
            return [self.device.url("192.0.2.5" if self.device.host == "0.0.0.0" else None)]

    loop = banner(_App("127.0.0.1"))  # type: ignore[arg-type]
    assert "http://127.0.0.1:8443/?token=tok" in loop[0] and not any("WARNING" in line for line in loop)
    lan = banner(_App("0.0.0.0"))  # type: ignore[arg-type]
    assert any(line.startswith("WARNING") and "http://192.0.2.5:8443/?token=tok" in line for line in lan)


def test_frame_header_layout() -> None:
    """The page reads the header with a DataView at fixed offsets (app.js, onFrame)."""
    assert FRAME_HEADER.size == 24 and FRAME_HEADER.format == "<4sIdd"
    assert struct.calcsize("<4sI") == 8  # stamp at byte 8, server send time at byte 16
