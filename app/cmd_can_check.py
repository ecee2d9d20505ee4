"""``pongbot can-check``: open the configured CAN bus, talk to the robot, print what was found.

The first thing to run at a new booth. With ``can.interface = "virtual"`` (the default) the
simulated robot node is started on the bus unless ``--no-sim`` is given; with a real
interface (socketcan, pcan, kvaser, ...) it talks to whatever robot is on the bus. It sends
heartbeats (no setpoints: the robot does not move) for ``--duration`` seconds and reports
the robot's state and fault, the feedback rate, the heartbeat echo and any bus errors.
Exit code 0 when the robot answers, 1 when nothing answers, 2 when the bus cannot be opened.
"""

from __future__ import annotations

import argparse
import time

from core.clock import MonotonicClock
from core.config import load_config
from core.io.can_link import LinkInitializationError, RobotLink


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-sim", action="store_true",
                   help="do not start the simulated robot on a virtual bus")
    p.add_argument("--duration", type=float, default=1.0, help="seconds to listen (1.0)")
    p.add_argument("--interface", default=None, help="override can.interface")
    p.add_argument("--channel", default=None, help="override can.channel")
    p.add_argument("--bitrate", type=int, default=None, help="override can.bitrate")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.interface:
        cfg.can.interface = args.interface
    if args.channel:
        cfg.can.channel = args.channel
    if args.bitrate:
        cfg.can.bitrate = args.bitrate
    if not args.duration > 0:
        raise ValueError(f"--duration must be positive, got {args.duration}")
    c = cfg.can
    print(f"bus: interface={c.interface} channel={c.channel} bitrate={c.bitrate} "
          f"dbc={c.dbc_file().name}")
    clock = MonotonicClock()
    node = None
    if c.interface == "virtual" and not args.no_sim:
        from core.sim.robot_node import SimRobotNode

        node = SimRobotNode(cfg, clock=clock).start()
        print("robot: simulated node started on the virtual bus (--no-sim to disable)")
    link = RobotLink(cfg, clock=clock)
    try:
        link.connect()
    except LinkInitializationError as err:
        print(f"FAIL: {err}")
        if node is not None:
            node.close()
        return 2
    try:
        return _check(link, cfg, args.duration)
    finally:
        link.disconnect()
        if node is not None:
            node.close()


def _check(link: RobotLink, cfg, duration: float) -> int:
    t0 = time.monotonic()
    first_fb = None
    n_fb0 = 0
    period = cfg.can.heartbeat_period_s
    due = t0
    while (now := time.monotonic()) < t0 + duration:
        if now >= due:
            link.heartbeat()
            due += period
        st = link.state()
        if st is not None and first_fb is None:
            first_fb, n_fb0 = now, link.stats.by_type["FeedbackFrame"]
        time.sleep(min(0.005, max(0.0, due - time.monotonic())))
    elapsed = time.monotonic() - t0
    st = link.state()
    stats = link.stats
    n_fb = stats.by_type["FeedbackFrame"]
    if st is None:
        last = f", last error: {stats.last_error}" if stats.last_error else ""
        print(f"FAIL: no robot feedback within {elapsed:.2f} s "
              f"(frames received: {stats.frames_received}, bad: {dict(stats.bad_frames)}, "
              f"send errors: {stats.send_errors}{last})")
        return 1
    span = time.monotonic() - first_fb
    rate = (n_fb - n_fb0) / span if span > 0 else float("nan")
    status = link.status()
    hb = link.robot_heartbeat()
    print(f"robot: state={status.state.name if status else 'no status'} "
          f"fault={status.fault_code.name if status else '?'} "
          f"estop={'engaged' if status and status.estop_engaged else 'released'} "
          f"stroke={'active' if st.stroke_active else 'idle'}")
    print(f"position: x={st.xyz_robot[0]:+.4f} y={st.xyz_robot[1]:+.4f} "
          f"z={st.xyz_robot[2]:+.4f} m")
    print(f"feedback: {n_fb} frames, {rate:.1f} Hz (expected {1 / cfg.robot.cycle_s:.1f} Hz)")
    if hb is not None:
        print(f"robot heartbeat: counter={hb.counter} echo of ours={hb.echo} "
              f"(last sent {link._hb_counter})")
    else:
        print("robot heartbeat: none received")
    print(f"link: {link.link_state}; sent={stats.frames_sent} received={stats.frames_received} "
          f"bad={dict(stats.bad_frames) or 'none'} send_errors={stats.send_errors} "
          f"receive_errors={stats.receive_errors}")
    if status is not None and status.fault_code.value:
        print(f"WARNING: robot reports fault {status.fault_code.name}; reset it "
              f"(the operator UI or RobotLink.reset_fault) once the cause is gone")
    return 0
