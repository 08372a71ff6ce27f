"""The paper's headset interface as a WebXR page (docs/teleop.md, "The WebXR page").

- `WebXRTeleop` (`server`): a `VRStreamTeleop` that serves the page over HTTPS and takes its
  controller stream on ``/ws/pose``; ``/ws/feed`` sends the page what it draws;
- `certs`: the self-signed certificate, made with the ``openssl`` CLI on first use;
- `feedback`: the force gauge and haptics, the calibration of the headset frame to the robot
  base, the stiffness ellipsoid (pure functions);
- `app`: ``impact teleop vr``, the teleop node over the device plus the page feed;
- ``static/``: the page (HTML + JS, no build step, nothing loaded from elsewhere);
  ``xr_shim.js``: a scripted ``navigator.xr`` for browser tests and ``impact bench teleop``.
"""

from __future__ import annotations

from importlib import resources

from impact_hal.teleop.webxr.certs import Certificate, config_dir, ensure_certificate
from impact_hal.teleop.webxr.feedback import Calibration, Ellipsoid, ForceBand, ellipsoid
from impact_hal.teleop.webxr.server import FEED_PATH, FRAME_HEADER, POSE_PATH, WebXRTeleop

__all__ = [
    "FEED_PATH",
    "FRAME_HEADER",
    "POSE_PATH",
    "Calibration",
    "Certificate",
    "Ellipsoid",
    "ForceBand",
    "WebXRTeleop",
    "config_dir",
    "ellipsoid",
    "ensure_certificate",
    "shim_script",
]


def shim_script() -> str:
    """The scripted WebXR runtime (``xr_shim.js``) to inject before the page loads, in tests."""
    return (resources.files(__name__) / "xr_shim.js").read_text(encoding="utf-8")
