"""``pongbot serve``: the appliance - loop process, FastAPI (one worker), Viser scene.

Starts on the simulated rig by default (``configs/rig.toml``), prints the URLs and, in
development mode, the operator token (random per start unless PONGBOT_OPERATOR_TOKEN is
set). Ctrl-C or SIGTERM: uvicorn stops serving, the app's lifespan ends, the supervisor
tells the loop to shut down (its runtime parks the robot) and the process exits.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import sys

from pydantic import ValidationError

from app.arg_types import seed
from app.settings import Settings, SettingsError
from core.config import load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="listen address (PONGBOT_HOST, 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (PONGBOT_PORT, 8000)")
    p.add_argument("--viser-port", type=int, default=None,
                   help="3-D scene port (PONGBOT_VISER_PORT, 8080)")
    p.add_argument("--data-dir", default=None, help="calibration store etc. (PONGBOT_DATA_DIR)")
    p.add_argument("--no-scene", action="store_true", help="do not start the Viser scene")
    p.add_argument("--seed", type=seed, default=0, help="simulator seed")


def build_settings(args: argparse.Namespace) -> Settings:
    over = {}
    for key in ("host", "port", "viser_port", "data_dir"):
        v = getattr(args, key, None)
        if v is not None:
            over[key] = v
    if getattr(args, "no_scene", False):
        over["scene"] = False
    try:
        return Settings(**over)
    except ValidationError as err:  # one line per problem, named as the operator set it
        probs = []
        for e in err.errors():
            key = str(e["loc"][0]) if e["loc"] else "?"
            where = (f"--{key.replace('_', '-')}" if key in over
                     else f"PONGBOT_{key.upper()}")
            probs.append(f"{where}: {e['msg']}")
        raise SettingsError("; ".join(probs)) from None


def check_rig_files(cfg) -> None:
    """Load the files the configuration names (the colour table, the CAN database) as
    the loop will; ValueError / OSError naming the file and the problem."""
    from core.io.can_protocol import load_protocol
    from core.vision.pipeline import resolve_classifier

    cal = cfg.calibration
    try:
        resolve_classifier(cfg.vision, cal)
    except ValueError as err:
        if not cal.colour_table:
            raise
        raise ValueError(f"{err} (the colour table of the active calibration, version "
                         f"{cal.version}: restore the file, or point the calibration "
                         "store's active.json at another version)") from None
    load_protocol(cfg.can.dbc_file())


def _stopping_server(base: type) -> type:
    """uvicorn's server (``base``), which also tells the app when the stop signal came
    (``app.state.stopping``): the endless responses (the MJPEG preview every page holds)
    end at their next frame, so the graceful shutdown reaches the lifespan's end -- the
    loop parking the robot -- at once instead of after its 3 s grace, the robot playing
    on meanwhile."""

    class StoppingServer(base):
        def handle_exit(self, sig, frame) -> None:
            self.config.app.state.stopping = True
            super().handle_exit(sig, frame)

    return StoppingServer


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from app.api import create_app, open_stores
    from app.calib_store import CalibrationError

    try:
        settings = build_settings(args)
    except SettingsError as err:
        print(f"pongbot serve: refusing to start: {err}", file=sys.stderr)
        return 2
    try:  # before viser and uvicorn, which hang on (or hide) an address they cannot bind
        socket.getaddrinfo(settings.host, settings.port, type=socket.SOCK_STREAM,
                           flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as err:
        print(f"pongbot serve: refusing to start: --host (PONGBOT_HOST) {settings.host!r} is "
              f"not an address to listen on ({err})", file=sys.stderr)
        return 2
    cfg_path = args.config or (str(settings.config_path) if settings.config_path else None)
    cfg = load_config(cfg_path)
    try:
        settings = settings.resolved(cfg)
    except SettingsError as err:
        print(f"pongbot serve: refusing to start: {err}", file=sys.stderr)
        return 2
    try:  # a stored calibration it cannot read: refuse here, before serving anything
        stores = open_stores(settings, cfg)
        run_cfg = stores.run_cfg
    except CalibrationError as err:
        print(f"pongbot serve: refusing to start: {err}", file=sys.stderr)
        return 2
    try:  # the files the loop process loads: a broken one would restart it forever
        check_rig_files(run_cfg)
    except (ValueError, OSError) as err:
        print(f"pongbot serve: refusing to start: {err}", file=sys.stderr)
        return 2
    if settings.scene and settings.viser_port == settings.port:
        print(f"pongbot serve: refusing to start: the 3-D scene's port (--viser-port, "
              f"PONGBOT_VISER_PORT) is the operator page's ({settings.port}); give it "
              "another", file=sys.stderr)
        return 2
    app = create_app(settings, cfg, seed=args.seed)
    shown_host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    base = f"http://{shown_host}:{settings.port}"
    mode = "development" if settings.dev_mode else "production"
    print(f"pongbot appliance ({mode} mode) on rig '{cfg.name}'")
    if stores.settings.note:
        print(f"  settings      : {stores.settings.note}")
    print(f"  operator page : {base}/")
    print(f"  API docs      : {base}/docs")
    if settings.scene:
        print(f"  3-D scene     : http://{shown_host}:{settings.viser_port}/")
    if settings.dev_mode and not os.environ.get("PONGBOT_OPERATOR_TOKEN"):
        print(f"  operator token: {settings.operator_token}   (generated for this run)")
        print(f"  operator link : {base}/#token={settings.operator_token}")
    print("Ctrl-C parks the robot and stops.", flush=True)
    # uvicorn handles SIGINT/SIGTERM (graceful shutdown -> lifespan end -> the loop parks)
    # and re-raises the signal afterwards with the handler it found: make that a no-op so
    # the process ends with status 0 after the clean shutdown.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, workers=1,
                            log_level="warning", ws_ping_interval=10,
                            timeout_graceful_shutdown=3)
    _stopping_server(uvicorn.Server)(config).run()
    # whether the robot parked is the loop's to say: its own last line (stderr) does
    print("pongbot serve: stopped.")
    return 0
