"""The monitor's recording in a real browser: rerun's web viewer, served over loopback from a short
recording, opened in Debian's chromium (through playwright, no browser download) with the WebGL
renderer (software rendering crashes the WebGPU path).

It checks that the viewer started without a panic or an error, that the active blueprint is the
monitor's (every panel by name, the ``sim_time`` timeline active), that the recording's data
reached the viewer (robot, scene and stiffness entities, read back from the viewer), and keeps a
screenshot: ``tmp_path/monitor_web_viewer.png``, and a copy in ``$IMPACT_TEST_ARTIFACTS`` when set.
Skips only where playwright or chromium is missing.
"""

from __future__ import annotations

import base64
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest
from browser_util import CHROMIUM, CHROMIUM_ARGS, playwright_or_skip
from test_monitor import sample_recording

# the recording as the viewer holds it, base64 in the page (a JSON array of a megabyte of numbers is slow)
SAVE_RECORDING_B64 = """() => {
    const bytes = window._handle.save_recording();
    let text = "";
    for (let i = 0; i < bytes.length; i += 0x8000) text += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
    return btoa(text);
}"""
START_TIMEOUT = 90.0  # s: the viewer's wasm compiles in ~20 s on one free core

T = TypeVar("T")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _until(fn: Callable[[], T | None], timeout: float, what: str, period: float = 0.5) -> T:
    """Poll `fn` until it returns something other than None (exceptions count as not yet)."""
    deadline = time.monotonic() + timeout
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = fn()
        except Exception as exc:  # the viewer answers with JS errors until it is ready
            last, value = exc, None
        if value is not None:
            return value
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last error: {last})")


def _http_ok(url: str) -> bool | None:
    with urllib.request.urlopen(url, timeout=2) as r:  # a loopback URL built here
        return True if r.status == 200 else None


def test_web_viewer_shows_the_monitor_blueprint_in_chromium(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    pytest.importorskip("pinocchio")
    sync_api = playwright_or_skip()
    import rerun.chunk as rc

    from impact_hal.monitor.blueprint import TIMELINE, Layout, panel_names, stiffness_range_for
    from impact_hal.monitor.recording import rerun_command

    t0 = time.monotonic()
    rrd = tmp_path / "short.rrd"
    sample_recording(rrd, seconds=1.0)
    names = panel_names(Layout(("wrist", "back"), stiffness_range_for(1000.0), (12.0, 36.0)))
    web, grpc = _free_port(), _free_port()
    log = (tmp_path / "rerun_serve.log").open("w")
    serve = ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc)]
    server = subprocess.Popen(
        [*rerun_command(), str(rrd), *serve],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: stopped as a whole below
    )
    shot = tmp_path / "monitor_web_viewer.png"
    console: list[tuple[str, str]] = []
    try:
        _until(lambda: _http_ok(f"http://127.0.0.1:{web}/"), 30.0, "the web viewer's HTTP server")
        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        url = f"http://127.0.0.1:{web}/?url={source}&renderer=webgl&persist=0&hide_welcome_screen"
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.on("console", lambda m: console.append((m.type, m.text)) if m.type != "debug" else None)
            page.on("pageerror", lambda e: console.append(("pageerror", str(e))))
            page.goto(url)
            page.wait_for_function("window._handle !== undefined", timeout=START_TIMEOUT * 1000)
            phases = {"viewer started": time.monotonic() - t0}

            def state() -> bytes | None:
                raw = bytes(page.evaluate("Array.from(window._handle.viewer_state())"))
                return raw if all(n.encode() in raw for n in names) else None

            viewer_state = _until(state, 30.0, "the monitor's panels in the viewer state")
            phases["blueprint active"] = time.monotonic() - t0

            def loaded() -> Path | None:
                saved = tmp_path / "from_viewer.rrd"
                saved.write_bytes(base64.b64decode(page.evaluate(SAVE_RECORDING_B64)))
                schema = rc.RrdReader(saved).store().schema()
                needed = {"/world/robot/panda_hand", "/world/scene/whiteboard", "/stiffness/k_st", "/cameras/wrist"}
                return saved if needed <= set(schema.entity_paths()) else None

            _until(loaded, 45.0, "the recording's data in the viewer", period=1.0)
            phases["data loaded"] = time.monotonic() - t0
            time.sleep(2.0)  # let a few frames render
            page.screenshot(path=str(shot))
            panicked = page.evaluate("window._handle.has_panicked()")
            browser.close()
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)
        log.close()
    if os.environ.get("IMPACT_TEST_ARTIFACTS"):
        out = Path(os.environ["IMPACT_TEST_ARTIFACTS"])
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, out / shot.name)
    elapsed = time.monotonic() - t0
    steps = ", ".join(f"{k} at {v:.1f} s" for k, v in phases.items())
    print(f"web viewer test: {elapsed:.1f} s ({steps}), screenshot {shot}")

    assert not panicked
    assert TIMELINE.encode() in viewer_state  # the blueprint's time panel made sim_time the active timeline
    # offline, the viewer's links to rerun's online examples fail to resolve; nothing else may fail
    errors = [t for k, t in console if k in ("error", "pageerror") and "net::ERR_" not in t]
    assert errors == [], f"console errors: {errors}"
    infos = " ".join(t for _, t in console)
    assert "backend: Gl" in infos and "WebGPU" not in infos.replace("DEVICE_TIER_WEBGPU", "")
    from PIL import Image

    with Image.open(shot) as im:
        colours = im.convert("RGB").resize((400, 250)).getcolors(maxcolors=100_000)
    assert colours is not None and len(colours) > 200  # panels with plots, images and the 3D scene, not a blank page
