"""``pongbot watch [--mode M] [--seconds N]``: run the simulated rig in real time in the
terminal and print once a second what the loop sees — focus, estimated ball position,
predicted impact, robot position, hits (the appliance without the web page: a quick look
at the loop from a terminal)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from app.arg_types import seed
from core.config import load_config
from core.runtime import RigRuntime
from core.telemetry import HitEvent, LoopStatus, Mode, Telemetry


def add_arguments(p: argparse.ArgumentParser) -> None:
    # (identification is a page/API experiment with its own excitation: not a watch mode)
    p.add_argument("--mode", default=Mode.EKF.value,
                   choices=[m.value for m in Mode if m != Mode.IDENTIFICATION],
                   help="operating mode (default ekf)")
    p.add_argument("--seconds", type=float, default=None, help="stop after N seconds")
    p.add_argument("--seed", type=seed, default=0, help="launcher / camera seed")


def _v(v, nd=2) -> str:
    return "-" if v is None else "(" + ", ".join(f"{x:+.{nd}f}" for x in v) + ")"


class _Latest:
    """Latest-wins slots filled by the loop thread, read by the printer."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.tel: Telemetry | None = None
        self.focus_tel: Telemetry | None = None
        self.status: LoopStatus | None = None
        self.hits: list[HitEvent] = []

    def __call__(self, rec) -> None:
        with self.lock:
            if isinstance(rec, Telemetry):
                self.tel = rec
                if rec.focus:
                    self.focus_tel = rec
            elif isinstance(rec, LoopStatus):
                self.status = rec
            elif isinstance(rec, HitEvent):
                self.hits.append(rec)


def format_line(t_s: float, tel: Telemetry | None, focus: Telemetry | None,
                st: LoopStatus | None, hits: list[HitEvent]) -> str:
    fps = st.fps if st else 0.0
    parts = [f"t={t_s:6.1f}s", f"fps={fps:4.1f}"]
    if tel is None:
        return " ".join([*parts, "waiting for the first frame"])
    parts.append(f"mode={tel.mode.value}")
    parts.append("FOCUS" if tel.focus else "no-focus")
    ball = focus.ball_xyz_robot if focus is not None else None
    parts.append(f"ball={_v(ball)}")
    imp = tel.impact or (focus.impact if focus is not None else None)
    parts.append("impact=-" if imp is None else
                 f"impact=(x {imp.x_m:+.2f}, z {imp.z_m:+.2f}, in {imp.t_s - tel.t_s:+.2f}s)")
    parts.append(f"robot={_v(tel.robot_xyz)}")
    reach = [h for h in hits if h.reachable]
    parts.append(f"hits={sum(h.hit for h in reach)}/{len(reach)}")
    if hits:
        h = hits[-1]
        parts.append(f"last={'HIT' if h.hit else 'miss'}(dx {h.dx_m:+.2f}, dz {h.dz_m:+.2f})")
    if st is not None and st.robot_fault:  # its watchdog, a limit: the robot stopped
        parts.append(f"ROBOT-FAULT={st.robot_fault}")
    if tel.faults:
        parts.append(f"faults={tel.faults[-1]}")
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.seconds is not None and not args.seconds > 0:
        raise ValueError("--seconds must be positive")
    if not cfg.simulated:  # it drives the robot in a prediction mode, with no operator
        raise ValueError(f"watch runs the simulated rig only; {args.config or 'the rig file'} "
                         "names a real camera or CAN bus (drive real hardware from "
                         "`pongbot serve`'s page)")
    rt = RigRuntime(cfg, realtime=True, seed=args.seed, mode=Mode(args.mode))
    latest = _Latest()
    stop = threading.Event()
    prev = signal.getsignal(signal.SIGTERM)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rt.start()
    worker = threading.Thread(target=rt.run, args=(stop, latest), name="loop", daemon=True)
    t0 = time.monotonic()
    worker.start()
    print(f"watching the simulated rig ({cfg.name}, mode {args.mode}); Ctrl-C to stop",
          flush=True)
    try:
        while not stop.is_set():
            stop.wait(1.0)
            el = time.monotonic() - t0
            with latest.lock:
                line = format_line(el, latest.tel, latest.focus_tel, latest.status,
                                   list(latest.hits))
                latest.focus_tel = None
            print(line, flush=True)
            if args.seconds is not None and el >= args.seconds:
                break
            if not worker.is_alive():
                print("the loop stopped", file=sys.stderr)
                break
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        worker.join(timeout=5.0)
        rt.stop()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, prev)
    st = rt.status()
    print(f"stopped: {st.frames} frames, {st.overruns} overruns, balls {st.balls}, "
          f"hits {st.hits}; robot "
          f"{'parked' if rt.park_failure is None else f'NOT parked: {rt.park_failure}'}")
    return 0
