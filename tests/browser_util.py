"""What the real-browser tests share: Debian's chromium driven by playwright (no browser
download), with WebGL through ANGLE on SwiftShader, as a machine without a GPU renders."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path(os.environ.get("IMPACT_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--use-angle=swiftshader",
    "--use-gl=angle",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--no-sandbox",
    "--disable-dev-shm-usage",
]


def playwright_or_skip() -> Any:
    """playwright's sync API, or a skip that names what is missing (playwright, or chromium)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    if not CHROMIUM.is_file():
        pytest.skip(f"chromium is missing: no {CHROMIUM} (apt install chromium, or set IMPACT_CHROMIUM)")
    return sync_api
