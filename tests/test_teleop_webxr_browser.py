"""The WebXR teleop page in a real browser, end to end on MuJoCo.

page (Debian's chromium through playwright, a scripted ``navigator.xr`` injected by the test:
`impact_hal.teleop.webxr.shim_script`) -> wss /ws/pose -> VRStreamTeleop (`WebXRTeleop`) ->
ClutchMapper -> the teleop node of ``impact teleop vr`` -> Zenoh -> the controller node on MuJoCo
(``python -m impact_hal.nodes.controller``, realtime, empty scene: a table) -> state, diagnostics,
wrist camera -> the page feed -> the page.

Checked, in one run: the TCP follows the scripted hand within 5 mm at rest (the target exactly);
a long thumbstick press calibrates (the TCP is then drawn where the controller touched it); a
short one hides and shows the XR page's camera panel (its frames stop, the desktop page's go on);
releasing the clutch pauses the target; pressing the table within the band fires no haptic
pulse, above it pulses that grow with the force; A retains the episode and B discards the next;
the 2D view of a second page without WebXR (the desktop fallback) shows the gauge reading
"above" and the camera panel with 240x320 frames, kept as a screenshot
(``tmp_path/teleop_2d_view.png``, and in ``$IMPACT_TEST_ARTIFACTS`` when set).

Timing: the hand moves by XR frames (the shim), never by wall time, and the controller's target
watchdog and the stream's max age are widened (2 s, 1.5 s), so a loaded machine slows the run
but does not change what it checks. Skips only when playwright or chromium (or openssl, zenoh,
MuJoCo) is missing, saying which.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from browser_util import CHROMIUM, CHROMIUM_ARGS, playwright_or_skip

REPO = Path(__file__).resolve().parent.parent
ROBOT = "panda"
BAND = (3.0, 10.0)  # N: the 2 cm press (~7 N) is within with margin for contact chatter, 5 cm (~12 N) above
CONFIG = """
robot = "panda"
[backend]
name = "mujoco"
scene = "empty"
seed = 0
[cameras.wrist]
height = 240
width = 320
fps = 15.0
[controller]
stiffness = "low"
[safety]
max_position_error = 0.2
workspace_min = [0.1, -0.6, -0.2]
workspace_max = [0.85, 0.6, 0.9]
"""
H0 = np.array([0.2, 1.1, -0.3])  # the controller's start, headset frame (local-floor, m)
R = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # OPENXR_TO_ROBOT, written out
CONTROLLER_FLAGS = ("--progress", "0", "--target-timeout", "2", "--spin", "0", "--camera-fps", "15")
SHIM_FPS = 36  # XR frames per second the shim plays (a headset's 72 would only slow a loaded machine)
TELEOP_FLAGS = ("--token", "tok", "--screen", "off", "--band", *map(str, BAND), "--max-age", "1.5", "--episode", "0")
FORCE_PULSE_MS = 80  # the page's force pulses (its calibration pulse lasts 150 ms)

T = TypeVar("T")


def until(fn: Callable[[], T | None], timeout: float, what: str, period: float = 0.05) -> T:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = fn()
        if value is not None and value is not False and not (isinstance(value, list) and not value):
            return value
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def tap(page: Any, button: str, frames: int = 3) -> None:
    """Press and release a controller button, each held for `frames` XR frames (the page sees both)."""
    for down in ("true", "false"):
        start = page.evaluate("__xrShim.frames")
        page.evaluate(f"__xrShim.set({{{button}: {down}}})")
        page.wait_for_function(f"__xrShim.frames > {start + frames}", timeout=10000)


class Graph:
    """The controller and ``impact teleop vr`` as processes, and a test node listening to both."""

    def __init__(self, tmp: Path) -> None:
        from impact_hal.transport import keys
        from impact_hal.transport.messages import EpisodeEvent, RobotObservation
        from impact_hal.transport.node import Node
        from impact_hal.transport.session import TransportConfig, free_port
        from impact_hal.types import ImpedanceTarget

        self.zenoh, self.web = free_port(), free_port()
        cfg = tmp / "webxr.toml"
        cfg.write_text(CONFIG)
        env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", XDG_CONFIG_HOME=str(tmp / "xdg"))
        common = ["--config", str(cfg), "--zenoh-port", str(self.zenoh)]
        self.logs = {name: (tmp / f"{name}.log").open("w") for name in ("controller", "teleop")}
        self.procs = [
            subprocess.Popen(
                [sys.executable, "-m", "impact_hal.nodes.controller", *common, *CONTROLLER_FLAGS],
                stdout=self.logs["controller"],
                stderr=subprocess.STDOUT,
                env=env,
                cwd=REPO,
            ),
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "impact_hal.cli",
                    "teleop",
                    "vr",
                    *common,
                    "--port",
                    str(self.web),
                    *TELEOP_FLAGS,
                ],
                stdout=self.logs["teleop"],
                stderr=subprocess.STDOUT,
                env=env,
                cwd=REPO,
            ),
        ]
        self.tmp = tmp
        self.states: list[tuple[float, np.ndarray, float]] = []
        self.targets: list[np.ndarray] = []
        self.events: list[tuple[str, int]] = []
        self.node = Node("webxr-test", ROBOT, transport=TransportConfig(port=self.zenoh), health_period=None)
        self.node.subscribe(keys.state(ROBOT), RobotObservation, self._on_state)
        self.node.subscribe(keys.target(ROBOT), ImpedanceTarget, lambda t: self.targets.append(t.pose.position.copy()))
        self.node.subscribe(keys.episode(ROBOT), EpisodeEvent, lambda e: self.events.append((e.kind.name, e.episode)))

    def _on_state(self, obs: Any) -> None:
        self.states.append((obs.stamp, obs.arm.tcp_pose.position.copy(), float(np.linalg.norm(obs.wrench.force))))

    def url(self) -> str:
        return f"https://127.0.0.1:{self.web}/?token=tok"

    def tcp(self) -> np.ndarray:
        return self.states[-1][1]

    def force(self, seconds: float = 0.3) -> float:
        t_end = self.states[-1][0]
        return float(np.mean([f for t, _, f in self.states[-500:] if t >= t_end - seconds]))

    def rest(self, seconds: float = 0.5, tol: float = 5e-4, timeout: float = 20.0) -> np.ndarray:
        """The TCP once it moved less than `tol` (m) over `seconds` of sim time."""

        def still() -> np.ndarray | None:
            recent = self.states[-600:]
            if len(recent) < 10:
                return None
            t_end = recent[-1][0]
            window = [p for t, p, _ in recent if t >= t_end - seconds]
            span = recent[-1][0] - recent[-len(window)][0]
            if span >= 0.9 * seconds and float(np.ptp(np.array(window), axis=0).max()) < tol:
                return recent[-1][1]
            return None

        return until(still, timeout, "the TCP to come to rest", period=0.1)

    def log(self, name: str) -> str:
        self.logs[name].flush()
        return (self.tmp / f"{name}.log").read_text()

    def close(self) -> None:
        self.node.close()
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in self.logs.values():
            f.close()


@pytest.fixture
def graph(tmp_path: Path) -> Iterator[Graph]:
    pytest.importorskip("zenoh")
    pytest.importorskip("mujoco")
    pytest.importorskip("websockets")
    if shutil.which("openssl") is None:
        pytest.skip("the page's certificate is made with the openssl CLI, which is not installed")
    g = Graph(tmp_path)
    try:
        yield g
    finally:
        g.close()


def test_the_page_teleoperates_the_simulated_robot(graph: Graph, tmp_path: Path) -> None:
    sync_api = playwright_or_skip()
    from impact_hal.teleop.webxr import shim_script
    from impact_hal.teleop.webxr.feedback import ForceBand

    g = graph
    t0 = time.monotonic()
    phases: dict[str, float] = {}
    console: list[tuple[str, str]] = []
    shot = tmp_path / "teleop_2d_view.png"
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            # bypass_csp: playwright's own waits evaluate strings, which the page's policy forbids
            opts = {"ignore_https_errors": True, "bypass_csp": True, "viewport": {"width": 1280, "height": 900}}
            xr_ctx, desk_ctx = browser.new_context(**opts), browser.new_context(**opts)
            xr_ctx.add_init_script(f"window.__xrShimOptions = {{fps: {SHIM_FPS}}};")
            xr_ctx.add_init_script(shim_script())
            xr, desk = xr_ctx.new_page(), desk_ctx.new_page()
            for page in (xr, desk):
                page.on("console", lambda m: console.append((m.type, m.text)))
                page.on("pageerror", lambda e: console.append(("pageerror", str(e))))
            until(lambda: g.states, 60.0, "the controller's first state")
            until(lambda: "open https://" in g.log("teleop"), 30.0, "the teleop command's banner")
            for page in (xr, desk):
                page.goto(g.url())
                page.wait_for_function("window.__impact && __impact.feeds > 2 && __impact.frames > 2", timeout=30000)
            phases["graph and pages up"] = time.monotonic() - t0

            # the desktop browser has no immersive session: its 2D view only, no buttons to enter
            desk.wait_for_function("!document.getElementById('xr-note').textContent.startsWith('Checking')")
            assert desk.is_hidden("#enter-ar") and desk.is_hidden("#enter-vr")
            assert "2D view" in desk.inner_text("#xr-note")

            xr.click("#enter-ar")
            xr.wait_for_function("__impact.poseOpen && __impact.xrMode === 'immersive-ar'", timeout=10000)
            xr.evaluate(f"__xrShim.set({{position: {H0.tolist()}}})")
            xr.wait_for_function("__impact.sentCount > 5")
            xr.evaluate("__xrShim.set({squeeze: true})")
            until(lambda: ("START", 0) in g.events, 10.0, "the episode to start on the clutch")

            # 1. follow: the hand moves 10 cm forward and left, 5 cm down; at rest the TCP is there
            anchor = g.rest()
            step = np.array([-0.05, -0.05, -0.08])
            hand = H0 + step
            xr.evaluate(f"__xrShim.moveTo({hand.tolist()}, 1.5)")  # < 2 mm per frame
            xr.wait_for_function("!__xrShim.busy()")
            at = g.rest()
            want = anchor + R @ step
            assert np.linalg.norm(g.targets[-1] - want) < 1e-6, (g.targets[-1], want)
            assert np.linalg.norm(at - want) < 5e-3, (at, want)
            phases["followed"] = time.monotonic() - t0

            # 2. calibrate: hold the thumbstick 1.5 s with the ring on the fingertips
            xr.evaluate("__xrShim.set({thumbstick: true})")
            xr.wait_for_function("__impact.calibrations === 1", timeout=15000)
            xr.evaluate("__xrShim.set({thumbstick: false})")
            ray = hand + np.array([0.0, 0.0, -0.05])  # the shim's ray origin, 5 cm ahead of the grip
            xr.wait_for_function("__impact.feed.calibration.calibrated && __impact.feed.tcp_xr !== null")
            tcp_xr = np.array(xr.evaluate("__impact.feed.tcp_xr"))
            assert np.linalg.norm(tcp_xr - ray) < 3e-3, (tcp_xr, ray)  # the TCP is drawn where it was touched
            assert xr.evaluate("__impact.panelVisible")  # a long press is no panel toggle

            # 3. a short press hides this page's camera panel: its frames stop, the desktop's go on
            tap(xr, "thumbstick")
            xr.wait_for_function("!__impact.panelVisible", timeout=5000)
            time.sleep(0.5)  # frames in flight
            xr_frames, desk_frames = xr.evaluate("__impact.frames"), desk.evaluate("__impact.frames")
            time.sleep(1.5)
            assert xr.evaluate("__impact.frames") <= xr_frames + 1
            assert desk.evaluate("__impact.frames") > desk_frames + 5
            tap(xr, "thumbstick")
            xr.wait_for_function(f"__impact.panelVisible && __impact.frames > {xr_frames + 5}", timeout=10000)
            phases["calibrated, panel toggled"] = time.monotonic() - t0

            # 4. release: the target pauses while the hand moves 10 cm
            xr.evaluate("__xrShim.set({squeeze: false})")
            until(lambda: ("PAUSE", 0) in g.events, 10.0, "PAUSE on the clutch release")
            n = len(g.targets)
            hand = hand + np.array([0.1, 0.0, 0.0])
            xr.evaluate(f"__xrShim.moveTo({hand.tolist()}, 0.7)")
            xr.wait_for_function("!__xrShim.busy()")
            held = g.rest()
            paused = np.array(g.targets[n:])
            assert len(paused) > 10 and float(np.ptp(paused, axis=0).max()) == 0.0  # re-sent, never moved
            assert np.linalg.norm(held - at) < 2e-3

            # 5. engage again and press the table: within the band no pulse, above it pulses that grow
            xr.evaluate("__xrShim.set({squeeze: true})")
            until(lambda: ("RESUME", 0) in g.events, 10.0, "RESUME on the clutch")
            band = ForceBand(*BAND)
            readings = []
            for depth, seconds in ((-0.02, 3.0), (-0.05, 0.5), (-0.065, 0.3)):  # target z, robot base frame
                # like an operator: move the hand, then correct what is left (a controller hold on the way
                # re-anchors the clutch, so the hand's travel and the target's may differ)
                for _ in range(4):
                    error = depth - g.targets[-1][2]
                    if abs(error) < 2e-3:
                        break
                    hand = hand + np.array([0.0, error, 0.0])  # the headset's +y is the robot's +z
                    xr.evaluate(f"__xrShim.moveTo({hand.tolist()}, {seconds if abs(error) > 0.01 else 0.2})")
                    xr.wait_for_function("!__xrShim.busy()")
                    g.rest(tol=1e-3)
                g.rest(tol=1e-3)  # settled: the impact's transient (which may pulse) is over
                since = xr.evaluate("performance.now()")
                time.sleep(1.0)
                force = g.force()
                pulses = xr.evaluate(f"__xrShim.pulses.filter(p => p.duration === {FORCE_PULSE_MS} && p.t > {since})")
                recent = [q["intensity"] for q in pulses]
                readings.append((depth, force, band.read(force), len(pulses), recent))
                if depth == -0.05:
                    desk.wait_for_function("document.getElementById('gauge').dataset.state === 'above'")
                    time.sleep(0.3)
                    desk.screenshot(path=str(shot))
                    gauge_box = desk.locator("#gauge").bounding_box()
                    panel_box = desk.locator("#camera-panel").bounding_box()
                    panel_ok = desk.evaluate(
                        """() => { const c = document.getElementById('camera-panel');
                        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                        let lo = 255, hi = 0; for (let i = 0; i < d.length; i += 4) { lo = Math.min(lo, d[i + 1]);
                        hi = Math.max(hi, d[i + 1]); } return [c.dataset.visible, hi - lo]; }"""
                    )
                    frame_size = desk.evaluate("__impact.frameSize")
                    desk_gauge = desk.inner_text("#gauge-state")
            (_, _, s_in, n_in, _), (_, f_above, s_above, _, p_above), (_, f_deep, _, _, p_deep) = readings
            assert s_in == "within" and n_in == 0, readings  # pressing within the band: no pulse
            assert s_above == "above" and len(p_above) >= 2 and f_deep > f_above, readings  # 10 a s, fewer if loaded
            assert abs(np.mean(p_above) - band.haptic(f_above)) < 0.12, readings  # the pulse says how far above
            assert np.mean(p_deep) > np.mean(p_above) + 0.05 or min(p_deep) == 1.0, readings
            phases["pressed"] = time.monotonic() - t0

            # 6. lift off the table (no more pulses), then A keeps episode 0, B drops episode 1
            hand = hand + np.array([0.0, 0.12, 0.0])
            xr.evaluate(f"__xrShim.moveTo({hand.tolist()}, 1.0)")
            xr.wait_for_function("!__xrShim.busy()")
            g.rest(tol=1e-3)
            time.sleep(0.5)
            count = xr.evaluate(f"__xrShim.pulses.filter(p => p.duration === {FORCE_PULSE_MS}).length")
            time.sleep(0.6)
            assert xr.evaluate(f"__xrShim.pulses.filter(p => p.duration === {FORCE_PULSE_MS}).length") == count
            # (with the clutch held, the next episode starts at once; released, it waits for the clutch)
            for button, kind, episode in (("a", "RETAIN", 0), ("b", "DISCARD", 1)):
                xr.evaluate(f"__xrShim.set({{{button}: true}})")
                until(lambda k=kind, e=episode: (k, e) in g.events, 10.0, f"{kind} of episode {episode}")
                time.sleep(0.3)  # held for a while: still one event
                xr.evaluate(f"__xrShim.set({{{button}: false, squeeze: false}})")
                if button == "a":
                    until(lambda: ("START", 1) in g.events, 10.0, "episode 1 starting on the held clutch")
            time.sleep(0.5)
            xr.wait_for_function(
                "__impact.feed.status.lines.some(l => l[0].startsWith('LAST') && l[0].includes('discarded'))"
            )
            phases["episodes ended"] = time.monotonic() - t0
            xr_stats = xr.evaluate("({sent: __impact.sentCount, fps: __impact.fps, err: __impact.lastError})")
            browser.close()
    except BaseException:
        print("--- teleop log ---\n" + g.log("teleop")[-4000:])
        print("--- controller log ---\n" + g.log("controller")[-2000:])
        raise
    if os.environ.get("IMPACT_TEST_ARTIFACTS"):
        out = Path(os.environ["IMPACT_TEST_ARTIFACTS"])
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, out / shot.name)
    steps = ", ".join(f"{k} at {v:.1f} s" for k, v in phases.items())
    print(f"webxr browser test: {time.monotonic() - t0:.1f} s ({steps}); presses {readings}; page {xr_stats}")

    episodes = [e for e in g.events if e[0] not in ("PAUSE", "RESUME")]
    assert episodes == [("START", 0), ("RETAIN", 0), ("START", 1), ("DISCARD", 1)], g.events
    assert xr_stats["err"] == "" and xr_stats["sent"] > 500
    errors = [t for k, t in console if k in ("error", "pageerror") and "favicon" not in t and "404" not in t]
    assert errors == [], errors

    # the 2D fallback view: the gauge reads above, the panel shows 240x320 frames, and the screenshot shows both
    assert desk_gauge == "above" and frame_size == [320, 240]
    assert panel_ok[0] == "true" and panel_ok[1] > 30  # a frame with content, not a blank canvas
    from PIL import Image

    with Image.open(shot) as im:
        rgb = np.asarray(im.convert("RGB")).astype(int)
    assert gauge_box is not None and panel_box is not None
    x, y, w, h = (int(v) for v in (gauge_box["x"], gauge_box["y"], gauge_box["width"], gauge_box["height"]))
    gauge_px = rgb[y : y + h, x : x + w].reshape(-1, 3)
    red = (gauge_px[:, 0] > 180) & (gauge_px[:, 1] < 110) & (gauge_px[:, 2] < 110)  # the lit "above" zone and text
    assert red.mean() > 0.02, red.mean()
    x, y, w, h = (int(v) for v in (panel_box["x"], panel_box["y"], panel_box["width"], panel_box["height"]))
    panel_px = rgb[y : y + h, x : x + w].reshape(-1, 3)
    assert len(np.unique(panel_px // 16, axis=0)) > 20  # the rendered wrist view, not one flat colour
