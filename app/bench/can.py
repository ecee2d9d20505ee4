"""``pongbot bench can``: the cost of the CAN path, each figure next to a baseline measured
in the same run.

1. codec: ``Protocol.encode``/``decode`` (cantools, strict, with the range check) of a
   SETPOINT and a FEEDBACK per message vs ``struct.pack``/``unpack`` of the same scaled
   fields (the cheapest hand-packed codec) -> ratio.
2. transport round trip: host SETPOINT -> a responder thread that decodes it and answers
   with an encoded FEEDBACK -> host decode, over the python-can virtual bus (the software
   and bus cost, no robot cycle) vs the same ping-pong with raw frames and no codec.
3. protocol round trip: setpoint -> first FEEDBACK the real-time ``SimRobotNode`` publishes
   after it handled the setpoint (dominated by the 14 ms robot cycle: ~cycle/2 expected).
4. simulated time: wall cost per robot cycle of node + link on simulated time (what the
   evaluation pays), CAN share vs the bare ``RobotModel``; sim seconds per wall second.
"""

from __future__ import annotations

import statistics
import struct
import threading
import time
import uuid

import can
import numpy as np

from core.clock import MonotonicClock, SimClock
from core.config import RigConfig
from core.frames import Setpoint
from core.io.can_link import RobotLink, open_bus
from core.io.can_protocol import (
    FeedbackFrame,
    HostHeartbeatFrame,
    SetpointFrame,
    load_protocol,
)
from core.sim.robot_node import SimRobotNode

Q = 1e-4  # 0.1 mm


def _pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p))


def _codec(n: int) -> dict:
    proto = load_protocol()
    sp = SetpointFrame(0.1234, -0.0321, 0.4567, 42)
    fbmsg = proto.encode(FeedbackFrame(0.1234, -0.0321, 0.4567, 7, False))
    fmt = struct.Struct("<hhhB")
    fbfmt = struct.Struct("<hhhBB")

    def ours_enc():
        proto.encode(sp)

    def ours_dec():
        proto.decode(fbmsg)

    def base_enc():
        data = fmt.pack(round(sp.x_m / Q), round(sp.y_m / Q), round(sp.z_m / Q), sp.sequence)
        can.Message(arbitration_id=0x110, data=data + b"\0", is_extended_id=False)

    raw = bytes(fbmsg.data)

    def base_dec():
        x, y, z, c, f = fbfmt.unpack(raw)
        FeedbackFrame(x * Q, y * Q, z * Q, c, bool(f & 1))

    out = {}
    for name, fn in [("encode_ours", ours_enc), ("decode_ours", ours_dec),
                     ("encode_struct", base_enc), ("decode_struct", base_dec)]:
        fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out[name + "_us"] = (time.perf_counter() - t0) / n * 1e6
    out["encode_ratio"] = out["encode_ours_us"] / out["encode_struct_us"]
    out["decode_ratio"] = out["decode_ours_us"] / out["decode_struct_us"]
    return out


def _pingpong(n: int, codec: bool) -> list[float]:
    cfg = RigConfig()
    cfg.can.channel = f"bench-{uuid.uuid4().hex[:8]}"
    host, robot = open_bus(cfg.can), open_bus(cfg.can)
    proto = load_protocol()
    stop = threading.Event()
    fb_raw = can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False)

    def responder():
        k = 0
        while not stop.is_set():
            m = robot.recv(0.05)
            if m is None:
                continue
            if codec:
                p = proto.decode(m)
                k += 1
                robot.send(proto.encode(FeedbackFrame(p.x_m, p.y_m, p.z_m, k & 0xFF, False)))
            else:
                robot.send(fb_raw)

    th = threading.Thread(target=responder, daemon=True)
    th.start()
    rtts = []
    try:
        for i in range(n):
            t0 = time.perf_counter()
            if codec:
                host.send(proto.encode(SetpointFrame(0.001 * (i % 100), 0.0, 0.2, i & 0xFF)))
            else:
                host.send(can.Message(arbitration_id=0x110, data=bytes(8),
                                      is_extended_id=False))
            m = host.recv(1.0)
            if m is None:
                continue
            if codec:
                proto.decode(m)
            rtts.append((time.perf_counter() - t0) * 1e3)
    finally:
        stop.set()
        th.join(1.0)
        host.shutdown()
        robot.shutdown()
    return rtts


def _protocol_rtt(n: int) -> list[float]:
    cfg = RigConfig()
    cfg.can.channel = f"bench-{uuid.uuid4().hex[:8]}"
    clock = MonotonicClock()
    node = SimRobotNode(cfg, clock=clock).start()
    host = open_bus(cfg.can)
    proto = load_protocol()
    rtts = []
    try:
        for i in range(n):
            host.send(proto.encode(HostHeartbeatFrame(i & 0xFF), timestamp=clock.now()))
            t_send = clock.now()
            host.send(proto.encode(SetpointFrame(0.0, 0.0, 0.2, i & 0xFF), timestamp=t_send))
            deadline = t_send + 0.2
            while clock.now() < deadline:
                m = host.recv(0.05)
                if m is None:
                    continue
                p = proto.decode(m)
                if isinstance(p, FeedbackFrame) and m.timestamp >= t_send:
                    rtts.append((clock.now() - t_send) * 1e3)
                    break
            time.sleep(0.003 * (i % 5))       # vary the phase against the robot cycle
    finally:
        node.close()
        host.shutdown()
    return rtts


def _sim_time(seconds: float) -> dict:
    """Node + link on simulated time; the robot model's own time is measured inside the
    same run (its ``advance`` is timed) and subtracted, leaving the CAN side's cost."""
    cfg = RigConfig()
    cfg.can.channel = f"bench-{uuid.uuid4().hex[:8]}"
    dt = cfg.camera.frame_period_s
    clock = SimClock()
    node = SimRobotNode(cfg, clock=clock)
    model_s = [0.0]
    advance = node.model.advance

    def timed_advance(t_s: float) -> None:
        t0 = time.perf_counter()
        advance(t_s)
        model_s[0] += time.perf_counter() - t0

    node.model.advance = timed_advance  # type: ignore[method-assign]
    with RobotLink(cfg, clock=clock, threaded=False) as link:
        t0 = time.perf_counter()
        while clock.now() < seconds:
            clock.advance(dt)
            node.run_until(clock.now())
            link.state()
            link.heartbeat()
            link.send_setpoint(Setpoint(0.3 * np.sin(clock.now()), 0.0, 0.2, clock.now()))
        total_s = time.perf_counter() - t0
    node.close()
    cycles = seconds / cfg.robot.cycle_s
    can_s = total_s - model_s[0]
    return {
        "sim_speed_x": seconds / total_s,
        "model_only_speed_x": seconds / model_s[0],
        "can_cost_per_cycle_us": can_s / cycles * 1e6,
        "model_cost_per_cycle_us": model_s[0] / cycles * 1e6,
        "can_share_of_1ms": can_s / cycles / 1e-3,
        "can_over_model": can_s / model_s[0],
    }


def run(cfg: RigConfig, quick: bool = False) -> dict:
    n_codec = 300 if quick else 3000
    n_rtt = 100 if quick else 1000
    n_proto = 25 if quick else 150
    res: dict = {"codec": _codec(n_codec)}
    c = res["codec"]
    print(f"codec per message   encode {c['encode_ours_us']:7.1f} us (cantools)  vs "
          f"{c['encode_struct_us']:5.1f} us (struct)  ratio {c['encode_ratio']:.1f}")
    print(f"                    decode {c['decode_ours_us']:7.1f} us (cantools)  vs "
          f"{c['decode_struct_us']:5.1f} us (struct)  ratio {c['decode_ratio']:.1f}")
    ours = _pingpong(n_rtt, codec=True)
    base = _pingpong(n_rtt, codec=False)
    res["transport_rtt_ms"] = {"median": statistics.median(ours), "p99": _pct(ours, 99),
                               "baseline_median": statistics.median(base),
                               "baseline_p99": _pct(base, 99),
                               "ratio_median": statistics.median(ours) / statistics.median(base)}
    r = res["transport_rtt_ms"]
    print(f"transport round trip (virtual bus, codec both ends)  median {r['median']:.3f} ms "
          f"p99 {r['p99']:.3f} ms  vs raw frames {r['baseline_median']:.3f} / "
          f"{r['baseline_p99']:.3f} ms  ratio {r['ratio_median']:.2f}")
    prt = _protocol_rtt(n_proto)
    res["setpoint_to_feedback_ms"] = {"median": statistics.median(prt), "p99": _pct(prt, 99),
                                      "n": len(prt), "robot_cycle_ms": cfg.robot.cycle_s * 1e3}
    p = res["setpoint_to_feedback_ms"]
    print(f"setpoint -> next feedback (real-time node)  median {p['median']:.2f} ms "
          f"p99 {p['p99']:.2f} ms  (robot cycle {p['robot_cycle_ms']:.0f} ms: ~half expected)")
    res["sim_time"] = _sim_time(1.0 if quick else 4.0)
    s = res["sim_time"]
    print(f"simulated time: node+link+model {s['sim_speed_x']:.1f}x real time; per 14 ms "
          f"cycle CAN side {s['can_cost_per_cycle_us']:.0f} us ({s['can_share_of_1ms']:.2f} of "
          f"1 ms) vs robot model {s['model_cost_per_cycle_us']:.0f} us "
          f"(ratio {s['can_over_model']:.2f})")
    return res
