"""``impact view FILE.rrd``: open a recording in rerun with the monitor's blueprint.

A recording written by `MonitorView` (``impact demo``, the monitor node's ``--save``) carries
the blueprint already, and the viewer shows it. A recording without one (or with
``--reset-blueprint``) gets the blueprint built for what it holds (its ``cameras/<name>``
entities), written as a ``.rbl`` for the recording's application id and loaded after it, so the
layout is the same for any recording that follows the monitor's entity paths (docs/monitor.md).

``--web`` serves rerun's web viewer on loopback with the WebGL renderer (software rendering
crashes the WebGPU path) instead of the native viewer.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from impact_hal.errors import ConfigError
from impact_hal.monitor.blueprint import CAMERAS, Layout, build_blueprint

__all__ = ["RecordingInfo", "add_view_parser", "cmd_view", "recording_info", "viewer_command"]


@dataclass(frozen=True)
class RecordingInfo:
    """What `impact view` needs to know of a .rrd: its application id, whether it carries a
    blueprint for it, and its camera names."""

    application_id: str
    has_blueprint: bool
    cameras: tuple[str, ...]


def recording_info(path: Path) -> RecordingInfo:
    """Read the stores and entity paths of `path` (ConfigError if it is not a rerun recording)."""
    import rerun.chunk as rc

    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        reader = rc.RrdReader(path)
        recordings = reader.recordings()
        blueprints = reader.blueprints()
    except Exception as exc:  # rerun raises its own error types for a bad file
        raise ConfigError(f"{path}: not a rerun recording ({exc})") from None
    if not recordings:
        raise ConfigError(f"{path}: holds no recording")
    entry = recordings[0]
    paths = reader.store(store=entry).schema().entity_paths()
    prefix = f"/{CAMERAS}/"
    cameras = tuple(sorted({p[len(prefix) :].split("/")[0] for p in paths if p.startswith(prefix)}))
    has_bp = any(b.application_id == entry.application_id for b in blueprints)
    return RecordingInfo(entry.application_id, has_bp, cameras)


def viewer_command(files: list[Path], web: bool, port: int, renderer: str) -> list[str]:
    """The ``rerun`` command line that opens `files` (native viewer, or the web viewer on loopback)."""
    from impact_hal.monitor.recording import rerun_command

    cmd = [*rerun_command(), *(str(f) for f in files)]
    if web:
        cmd += ["--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", str(port), "--renderer", renderer]
    return cmd


def cmd_view(args: argparse.Namespace) -> int:
    """Open a recording (demo, monitor, eval or record) in rerun with the monitor's blueprint."""
    path = Path(args.file)
    info = recording_info(path)
    files = [path]
    with tempfile.TemporaryDirectory(prefix="impact_view_") as tmp:
        if args.reset_blueprint or not info.has_blueprint:
            layout = Layout(cameras=info.cameras)
            rbl = Path(tmp) / "impact_monitor.rbl"
            build_blueprint(layout).save(info.application_id, str(rbl))
            files.append(rbl)
        cmd = viewer_command(files, args.web, args.port, args.renderer)
        if args.print_command:
            print(" ".join(cmd))
            return 0
        try:
            return subprocess.run(cmd, check=False).returncode
        except KeyboardInterrupt:
            return 0


def add_view_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``impact view`` on the CLI's subparsers."""
    p = subparsers.add_parser("view", help="open a .rrd recording with the monitor's blueprint", description=__doc__)
    p.add_argument("file", help="a .rrd recording (impact demo, the monitor's --save, impact eval or record)")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of a native window")
    p.add_argument("--port", type=int, default=9090, help="web viewer port (with --web)")
    p.add_argument(
        "--renderer", default="webgl", choices=("webgl", "webgpu"), help="web viewer renderer (default webgl)"
    )
    p.add_argument("--reset-blueprint", action="store_true", help="use a fresh monitor blueprint, not the file's")
    p.add_argument("--print-command", action="store_true", help="print the rerun command instead of running it")
    p.set_defaults(func=cmd_view)
    return p
