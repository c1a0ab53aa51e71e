"""The service's runtime entry: settings from flags + ``PRFUSION_*`` variables, then uvicorn.

`prfusion serve` is `tools.serve`, which adds ``--demo`` (a rendered SynthTown map) on top of this.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sensordata.rigs import read_calibration
from service.settings import Settings, is_loopback_host

log = logging.getLogger("prfusion.service")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="address to bind (default 127.0.0.1; others need API keys)")
    parser.add_argument("--port", type=int, help="port (default 8000)")
    parser.add_argument("--data-dir", type=Path, help="place store directory (default ./var)")
    parser.add_argument(
        "--checkpoint", type=Path, help="model checkpoint (default: the served prfusion++-robust-experts)"
    )
    parser.add_argument("--keys-file", type=Path, help="API keys file: role:TOKEN per line")
    parser.add_argument("--rig", type=Path, help="default rig, a calib.json file (default: SynthTown's)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])


def settings_from_args(args: argparse.Namespace) -> Settings:
    flags = {
        "host": args.host,
        "port": args.port,
        "data_dir": args.data_dir,
        "checkpoint": args.checkpoint,
        "keys_file": args.keys_file,
        "rig": getattr(args, "rig", None),
        "log_level": args.log_level,
        "demo": True if getattr(args, "demo", False) else None,
    }
    return Settings(**{name: value for name, value in flags.items() if value is not None})


def checkpoint_problem(path: Path | None) -> str | None:
    """Why the checkpoint cannot load, when that shows without torch: missing, unreadable, or neither a
    PyTorch zip archive nor a legacy pickle. None: it may load (the loader then has the last word)."""
    if path is None:
        return None
    try:
        with open(path, "rb") as handle:
            head = handle.read(4)
    except OSError as err:
        return f"cannot load the checkpoint {path}: {err.strerror or err}"
    if head != b"PK\x03\x04" and not head.startswith(b"\x80"):
        return f"cannot load the checkpoint {path}: not a PyTorch checkpoint (no zip or pickle header)"
    return None


def main(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except ValueError as err:
        print(f"prfusion serve: invalid settings: {err}", file=sys.stderr)
        return 2
    return serve(settings)


def serve(settings: Settings, on_ready: Callable[[Any], Any] | None = None) -> int:
    """Check the keys and the rig file, then run uvicorn until stopped; 2 when the settings are unusable."""
    try:
        keys = settings.key_table()
        read_calibration(settings.rig)
    except ValueError as err:
        print(f"prfusion serve: {err}", file=sys.stderr)
        return 2
    if (
        settings.keys_file is not None
        and settings.keys_file.exists()
        and settings.keys_file.stat().st_mode & 0o077
    ):
        print(
            f"prfusion serve: warning: {settings.keys_file} is readable by other users; chmod 600 it",
            file=sys.stderr,
        )
    if not keys and not is_loopback_host(settings.host):
        print(
            f"prfusion serve: refusing to bind {settings.host} without API keys; set PRFUSION_API_KEYS="
            '"reader:TOKEN,operator:TOKEN,admin:TOKEN" or --keys-file, or bind 127.0.0.1',
            file=sys.stderr,
        )
        return 2

    problem = checkpoint_problem(settings.checkpoint) if settings.exit_on_load_failure else None
    if problem is not None:  # found before the imports (tens of seconds on a loaded machine)
        print(f"prfusion serve: {problem}; exiting", file=sys.stderr)
        return 3

    from service.decode import set_opencv_pixel_limit  # before anything imports cv2
    from service.memory import limit_arenas

    set_opencv_pixel_limit(settings.max_image_side)
    limit_arenas(2)  # before the thread pools start: memory freed by a large request goes back

    import uvicorn

    from index.threads import available_cores, configure_threads
    from service.app import create_app
    from service.observability import configure_logging

    configure_logging(settings.log_level)
    configure_threads(settings.torch_threads or available_cores(), settings.faiss_threads or None)
    if not keys:
        log.warning("no API keys configured: every request is served as admin (loopback only)")
    app = create_app(settings, on_ready=on_ready)
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host=settings.host,
            port=settings.port,
            log_config=None,
            access_log=False,
            timeout_graceful_shutdown=10,
            limit_concurrency=settings.max_connections,  # 503 beyond: a flood cannot exhaust memory
            timeout_keep_alive=settings.keep_alive_s,
            h11_max_incomplete_event_size=64 * 1024,  # request line + headers
        )
    )
    fatal: list[str] = []

    def stop_on_fatal(reason: str) -> None:
        """Loading failed (service/state.py): say why in one line and end the process."""
        fatal.append(reason)
        print(f"prfusion serve: {reason}; exiting", file=sys.stderr, flush=True)
        server.should_exit = True

    app.state.service.on_fatal = stop_on_fatal
    server.run()
    return 3 if fatal else 0
