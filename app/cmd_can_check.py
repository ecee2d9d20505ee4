"""``pongbot can-check``: open the configured CAN bus, talk to the robot, print what was found.

The first thing to run at a new booth. With ``can.interface = "virtual"`` (the default) the
simulated robot node is started on the bus unless ``--no-sim`` is given; with a real
interface (socketcan, pcan, kvaser, ...) it talks to whatever robot is on the bus. It sends
heartbeats (no setpoints: the robot does not move) for ``--duration`` seconds and reports
the robot's state and fault, the feedback rate, the heartbeat echo and any bus errors (CAN
error frames in words, with a hint).

The robot must keep its protocol (``configs/robot.dbc``): FEEDBACK every ``robot.cycle_s``
(within ``--rate-tolerance``, 20 %), STATUS and ROBOT_HEARTBEAT every
``STATUS_EVERY_CYCLES`` cycles, our heartbeat counter echoed; no other host may drive it.
Exit code 0 when the robot answers by the protocol (warnings allowed), 1 when nothing
answers or the robot misses the protocol (each reason on a ``FAIL:`` line), 2 when the bus
cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import subprocess
import time
from dataclasses import dataclass, field

from core.clock import MonotonicClock
from core.config import CanConfig, load_config
from core.io.can_link import LinkInitializationError, RobotLink, RobotLinkError
from core.io.can_protocol import STATUS_EVERY_CYCLES, RobotHeartbeatFrame

#: How far (counters) the robot's echo of our heartbeat may lag the last one we sent:
#: the robot reports every STATUS_EVERY_CYCLES cycles; a busy host adds some.
ECHO_LAG_S = 0.5
#: Feedback measured over fewer cycles than this gives no rate verdict (too short).
MIN_RATE_CYCLES = 10
#: Interfaces whose bitrate is set outside python-can (``can.bitrate`` is not applied).
BITRATE_OUTSIDE = {"socketcan": "bitrate set by the interface (ip link)",
                   "virtual": "bitrate: none (virtual bus)"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-sim", action="store_true",
                   help="do not start the simulated robot on a virtual bus")
    p.add_argument("--duration", type=float, default=1.0, help="seconds to listen (1.0)")
    p.add_argument("--interface", default=None, help="override can.interface")
    p.add_argument("--channel", default=None, help="override can.channel")
    p.add_argument("--bitrate", type=int, default=None, help="override can.bitrate")
    p.add_argument("--rate-tolerance", type=float, default=0.2,
                   help="accepted relative deviation of the feedback rate from "
                        "1 / robot.cycle_s (0.2)")


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    cfg = load_config(args.config)
    for flag, key in (("--interface", "interface"), ("--channel", "channel"),
                      ("--bitrate", "bitrate")):
        value = getattr(args, key)
        if value is None:
            continue
        try:
            setattr(cfg.can, key, value)  # validated as the config file's can.<key>
        except ValidationError as err:
            raise ValueError(f"{flag} {value}: {err.errors()[0]['msg']}") from None
    if not args.duration > 0:
        raise ValueError(f"--duration must be positive, got {args.duration}")
    tolerance = getattr(args, "rate_tolerance", 0.2)
    if not 0 < tolerance < 1:
        raise ValueError(f"--rate-tolerance must lie in (0, 1), got {tolerance}")
    c = cfg.can
    print(f"bus: {bus_line(c)} dbc={c.dbc_file().name}")
    if c.interface == "socketcan":
        for line in socketcan_report(c, socketcan_details(c.channel)):
            print(line)
    clock = MonotonicClock()
    node = None
    if c.interface == "virtual" and not args.no_sim:
        from core.sim.robot_node import SimRobotNode

        node = SimRobotNode(cfg, clock=clock).start()
        print("robot: simulated node started on the virtual bus (--no-sim to disable)")
    # this command prints the link's faults itself; its log would repeat them on stderr
    link_log = logging.getLogger("core.io.can_link")
    level = link_log.level
    link_log.setLevel(logging.ERROR)
    try:
        link = RobotLink(cfg, clock=clock)
        try:
            link.connect()
        except LinkInitializationError as err:
            print(f"FAIL: {err}")
            return 2
        try:
            return _check(link, cfg, args.duration, tolerance, simulated=node is not None)
        finally:
            link.disconnect()
    finally:
        link_log.setLevel(level)
        if node is not None:
            node.close()


def bus_line(c: CanConfig) -> str:
    """The bus as opened; the bitrate only where python-can applies it."""
    rate = BITRATE_OUTSIDE.get(c.interface, f"bitrate={c.bitrate}")
    return f"interface={c.interface} channel={c.channel} {rate}"


def socketcan_details(channel: str, runner=subprocess.run) -> dict | None:
    """``ip -details -json link show <channel>``'s CAN part: state, bitrate, restart_ms,
    berr_counter (None when ``ip`` is missing or says nothing)."""
    try:
        out = runner(["ip", "-details", "-json", "link", "show", channel],
                     capture_output=True, text=True, timeout=2.0, check=False)
        links = json.loads(out.stdout or "[]")
    except (OSError, ValueError, subprocess.SubprocessError):
        return None
    if not links or not isinstance(links, list):
        return None
    info = (links[0].get("linkinfo") or {}).get("info_data") or {}
    flags = links[0].get("flags") or []
    return {"up": "UP" in flags, "state": info.get("state"),
            "bitrate": (info.get("bittiming") or {}).get("bitrate"),
            "restart_ms": info.get("restart_ms"), "berr_counter": info.get("berr_counter")}


def socketcan_report(c: CanConfig, d: dict | None) -> list[str]:
    """What ``ip`` says about the interface, with the warnings a booth needs."""
    if d is None:
        return [f"interface {c.channel}: (no details: `ip -details link show {c.channel}`)"]
    lines = [f"interface {c.channel}: {'up' if d['up'] else 'DOWN'}, "
             f"state {d['state'] or '?'}, bitrate {d['bitrate'] or '?'}, "
             f"restart-ms {d['restart_ms'] if d['restart_ms'] is not None else '?'}"]
    if not d["up"]:
        lines.append(f"WARNING: {c.channel} is down: `sudo ip link set {c.channel} up type "
                     f"can bitrate {c.bitrate} restart-ms 100`")
    if d["restart_ms"] == 0:
        lines.append(f"WARNING: restart-ms is 0 on {c.channel}: after a bus-off the "
                     f"controller stays off the bus (reopening the socket does not restart "
                     f"it); set `restart-ms 100`")
    if d["bitrate"] and d["bitrate"] != c.bitrate:
        lines.append(f"note: can.bitrate = {c.bitrate} is not applied on socketcan; the "
                     f"interface runs at {d['bitrate']} and the robot must too")
    if d["state"] == "BUS-OFF":
        lines.append(f"WARNING: {c.channel} is bus-off: wiring, bitrate, termination; "
                     f"restart it (restart-ms, or `ip link set {c.channel} down` and up)")
    return lines


@dataclass
class Observation:
    """What ``_check`` saw; judged by :func:`problems` (deterministic)."""

    cycle_s: float
    heartbeat_period_s: float
    fb_frames: int = 0          # feedback frames between the first and the newest stamp
    fb_span_s: float = 0.0      # newest - first feedback stamp (the robot's publication)
    status_frames: int = 0
    robot_heartbeats: int = 0
    robot_hb: RobotHeartbeatFrame | None = None
    hb_sent: int = 0            # our last heartbeat counter that went out
    listen_s: float = 0.0       # since the first feedback (to judge what must have come)
    bad: dict = field(default_factory=dict)
    last_by_kind: dict = field(default_factory=dict)
    fault: str | None = None

    @property
    def rate_hz(self) -> float:
        return self.fb_frames / self.fb_span_s if self.fb_span_s > 0 else math.nan


def problems(o: Observation, tolerance: float = 0.2,
             simulated: bool = False) -> tuple[list[str], list[str]]:
    """(failures, warnings) of a robot that answered. ``simulated``: the robot is the
    simulated node in this process (a busy host slows it): its rate is only a warning."""
    fails, warns = [], []
    expected = 1 / o.cycle_s
    if o.fb_span_s >= MIN_RATE_CYCLES * o.cycle_s:
        if abs(o.rate_hz / expected - 1) > tolerance:
            (warns if simulated else fails).append(
                f"feedback at {o.rate_hz:.1f} Hz, expected {expected:.1f} Hz "
                f"+-{tolerance:.0%} (robot.cycle_s = {o.cycle_s} s): another firmware or "
                f"cycle, or feedback frames lost"
                + (" (the simulated robot: a busy host slows it)" if simulated else ""))
    else:
        warns.append("too short to measure the feedback rate (raise --duration)")
    status_period = STATUS_EVERY_CYCLES * o.cycle_s
    if o.listen_s >= 3 * status_period:
        for name, n in (("STATUS", o.status_frames), ("ROBOT_HEARTBEAT", o.robot_heartbeats)):
            if n == 0:
                fails.append(f"no {name} frame in {o.listen_s:.2f} s (the robot sends one "
                             f"every {STATUS_EVERY_CYCLES} cycles = {status_period:.3f} s)")
    if o.robot_hb is not None and o.hb_sent:
        lag = (o.hb_sent - o.robot_hb.echo) & 0xFF
        if lag > max(STATUS_EVERY_CYCLES, math.ceil(ECHO_LAG_S / o.heartbeat_period_s)):
            fails.append(f"the robot does not echo our heartbeat (echo {o.robot_hb.echo}, "
                         f"we sent up to {o.hb_sent}): it does not receive our frames")
    if o.bad.get("other_host"):
        fails.append(f"{o.bad['other_host']} frame(s): {o.last_by_kind['other_host']}")
    if o.bad.get("error_busoff"):
        fails.append("the CAN controller went bus-off (see the error frames)")
    foreign = {k: n for k, n in o.bad.items() if k in ("unknown_id", "wrong_dlc")}
    if foreign:
        warns.append(f"frames that are not the robot's {foreign}: another device on the "
                     f"robot's bus? it must be dedicated (the ids collide with CANopen's)")
    if o.fault:
        fails.append(f"link fault: {o.fault}")
    return fails, warns


def _error_frame_lines(bad: dict, last_by_kind: dict) -> list[str]:
    return [f"  {n} x {kind}: {last_by_kind.get(kind, '')}"
            for kind, n in sorted(bad.items(), key=lambda kv: -kv[1])
            if kind.startswith("error_")]


def _check(link: RobotLink, cfg, duration: float, tolerance: float = 0.2,
           simulated: bool = False) -> int:
    t0 = time.monotonic()
    first = None          # (stamp, feedback count) of the first feedback seen
    first_wall = None
    period = cfg.can.heartbeat_period_s
    due = t0
    send_failures = 0
    hb_sent = 0
    n_st0 = n_hb0 = 0
    while (now := time.monotonic()) < t0 + duration:
        if now >= due:
            try:
                hb_sent = link.heartbeat()
            except RobotLinkError:
                send_failures += 1
            due += period
        st = link.state()
        if st is not None and first is None:
            first, first_wall = (st.t_s, link.stats.by_type["FeedbackFrame"]), now
            n_st0, n_hb0 = (link.stats.by_type["StatusFrame"],
                            link.stats.by_type["RobotHeartbeatFrame"])
        time.sleep(min(0.005, max(0.0, due - time.monotonic())))
    elapsed = time.monotonic() - t0
    st = link.state()
    stats = link.stats
    bad, last_by_kind = dict(stats.bad_frames), dict(stats.last_by_kind)
    if st is None:
        print(f"FAIL: no robot feedback within {elapsed:.2f} s "
              f"(frames received: {stats.frames_received}, bad: {bad}, "
              f"send errors: {stats.send_errors}, heartbeats not sent: {send_failures})")
        if link.fault_reason:
            print(f"  link fault: {link.fault_reason}")
        if any(k.startswith("error_") for k in bad):
            print("CAN error frames:")
            for line in _error_frame_lines(bad, last_by_kind):
                print(line)
        elif stats.last_error:
            print(f"  last error: {stats.last_error}")
        return 1
    n_fb = stats.by_type["FeedbackFrame"]
    if first is None:     # the first feedback came with the last look
        first, first_wall = (st.t_s, n_fb), time.monotonic()
    obs = Observation(
        cycle_s=cfg.robot.cycle_s, heartbeat_period_s=period,
        fb_frames=n_fb - first[1], fb_span_s=st.t_s - first[0],
        status_frames=stats.by_type["StatusFrame"] - n_st0,
        robot_heartbeats=stats.by_type["RobotHeartbeatFrame"] - n_hb0,
        robot_hb=link.robot_heartbeat(), hb_sent=hb_sent,
        listen_s=time.monotonic() - first_wall, bad=bad, last_by_kind=last_by_kind,
        fault=link.fault_reason)
    status = link.status()
    hb = obs.robot_hb
    print(f"robot: state={status.state.name if status else 'no status'} "
          f"fault={status.fault_code.name if status else '?'} "
          f"estop={'engaged' if status and status.estop_engaged else 'released'} "
          f"stroke={'active' if st.stroke_active else 'idle'}")
    print(f"position: x={st.xyz_robot[0]:+.4f} y={st.xyz_robot[1]:+.4f} "
          f"z={st.xyz_robot[2]:+.4f} m")
    print(f"feedback: {n_fb} frames, {obs.rate_hz:.1f} Hz "
          f"(expected {1 / cfg.robot.cycle_s:.1f} Hz)")
    if hb is not None:
        print(f"robot heartbeat: counter={hb.counter} echo of ours={hb.echo} "
              f"(last sent {hb_sent})")
    else:
        print("robot heartbeat: none received")
    print(f"link: {link.link_state}; sent={stats.frames_sent} received={stats.frames_received} "
          f"bad={bad or 'none'} send_errors={stats.send_errors} "
          f"receive_errors={stats.receive_errors}")
    if any(k.startswith("error_") for k in bad):
        print("CAN error frames:")
        for line in _error_frame_lines(bad, last_by_kind):
            print(line)
    fails, warns = problems(obs, tolerance, simulated)
    if status is not None and status.fault_code.value:
        warns.append(f"robot reports fault {status.fault_code.name}; reset it "
                     f"(the operator UI or RobotLink.reset_fault) once the cause is gone")
    for w in warns:
        print(f"WARNING: {w}")
    for f in fails:
        print(f"FAIL: {f}")
    return 1 if fails else 0
