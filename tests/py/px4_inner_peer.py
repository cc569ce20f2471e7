"""A stand-in for PX4 as the rig's inner loop (bridge mode px4-inner), on both of PX4's links.
Written against pymavlink only, independently of the rig.

Simulator link (TCP client, or the far end of the bridge's serial port: peer_link.py): reads
HIL_SENSOR (gyro, FRD) and HIL_STATE_QUATERNION (attitude NED/FRD) and answers every HIL_SENSOR with one HIL_ACTUATOR_CONTROLS (strict lockstep, PX4
quad-X motor order, the MAV_MODE_FLAG_SAFETY_ARMED bit as armed).

Offboard link (UDP): plays the vehicle (system 1, component 1). HEARTBEAT every second of
simulated time (HIL_SENSOR time_usec, as PX4's lockstep clock): MAV_TYPE_QUADROTOR,
MAV_AUTOPILOT_PX4, base_mode CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed, custom_mode
main << 16 (| sub << 24). Answers COMPONENT_ARM_DISARM (400) and DO_SET_MODE (176) with
COMMAND_ACK; OFFBOARD is DENIED unless a SET_ATTITUDE_TARGET arrived within the last 0.5 s (as
PX4 needs the stream first); armed in OFFBOARD without a setpoint for 1 s it falls back to HOLD
(PX4's COM_OF_LOSS_T). Before each HIL_SENSOR answer it reads everything on the offboard link,
so a setpoint sent before that HIL_SENSOR is flown in the same step.

Flight: disarmed, the motors output 0 (the vehicle rests on the ground); armed but not in
OFFBOARD (HOLD), it holds level at the vehicle's weight m g (as PX4's HOLD would hover; on
the ground this does not lift off). Armed in OFFBOARD it tracks the newest SET_ATTITUDE_TARGET: quaternion error PD on
the attitude (body FRD), the yaw-rate feed-forward, and the collective thrust
T = T_min + t (T_max - T_min) of the normalised thrust t, mixed onto the four motors.

Usage: px4_inner_peer.py SIM_PORT|pty:PATH OFFBOARD_BIND_PORT BRIDGE_PORT [KICK_S]
With KICK_S, at that simulated time it leaves OFFBOARD for HOLD once (as an operator or a
failsafe would), to check that the bridge notices and switches it back.
Prints one JSON summary line; exits 0 when the bridge closes the simulator link.
"""
import json
import math
import os
import socket
import sys

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from peer_link import connect  # noqa: E402

# The rig's default vehicle (configs/helix-calm.toml).
MASS, G = 1.0, 9.8
IXX, IYY, IZZ = 4.0e-3, 4.0e-3, 8.4e-3
B, D, ARM = 2.72e-5, 1.0e-6, 0.2 / math.sqrt(2.0)
W_MIN, W_MAX = 0.0, 500.0
T_MIN, T_MAX = 4 * B * W_MIN * W_MIN, 4 * B * W_MAX * W_MAX
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAIN_AUTO, SUB_LOITER, MAIN_OFFBOARD = 4, 3, 6
HOLD_MODE = (MAIN_AUTO << 16) | (SUB_LOITER << 24)
OFFBOARD_MODE = MAIN_OFFBOARD << 16
TYPE_MASK_EXPECTED = 3  # body roll and pitch rates ignored


def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def mix(thrust, tr, tp, ty):
    """PX4 quad-X (FRD): 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW.
    Returns motor outputs for the bridge's thrust-linear law (thrust_i = B u_i W_MAX²)."""
    k = D / B
    t = [
        thrust / 4 - tr / (4 * ARM) + tp / (4 * ARM) + ty / (4 * k),
        thrust / 4 + tr / (4 * ARM) - tp / (4 * ARM) + ty / (4 * k),
        thrust / 4 + tr / (4 * ARM) + tp / (4 * ARM) - ty / (4 * k),
        thrust / 4 - tr / (4 * ARM) - tp / (4 * ARM) - ty / (4 * k),
    ]
    return [max(0.0, min(1.0, ti / (B * W_MAX * W_MAX))) for ti in t]


class Vehicle:
    def __init__(self, udp, bridge_addr):
        self.udp = udp
        self.bridge = bridge_addr
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.armed = False
        self.custom_mode = HOLD_MODE
        self.sp = None           # (q NED/FRD, thrust 0..1, yaw rate FRD)
        self.sp_time_us = None   # sim time the newest setpoint arrived
        self.sp_boot_ms = None   # its time_boot_ms
        self.now_us = 0
        self.last_hb_us = None
        self.s = {
            "setpoints": 0, "setpoints_before_arm_request": 0, "bad_setpoints": 0,
            "arm_requests": 0, "mode_requests": 0, "acks": {}, "mode_changes": [],
            "heartbeats_sent": 0, "offboard_losses": 0, "other_msgs": {},
            "first_arm_request_s": None, "engaged_s": None,
        }

    def send(self, msg):
        self.udp.sendto(msg.pack(self.mav), self.bridge)

    def offboard(self):
        return self.custom_mode == OFFBOARD_MODE

    def engaged(self):
        return self.armed and self.offboard() and self.sp is not None

    def change(self, armed, mode):
        if (armed, mode) != (self.armed, self.custom_mode):
            self.armed, self.custom_mode = armed, mode
            self.s["mode_changes"].append({
                "t_s": self.now_us * 1e-6, "armed": armed,
                "mode": "OFFBOARD" if mode == OFFBOARD_MODE else "HOLD"})
            if self.engaged() and self.s["engaged_s"] is None:
                self.s["engaged_s"] = self.now_us * 1e-6

    def ack(self, m, result):
        key = "%d:%d" % (m.command, result)
        self.s["acks"][key] = self.s["acks"].get(key, 0) + 1
        self.send(mavlink2.MAVLink_command_ack_message(
            m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def handle(self, m):
        t = m.get_type()
        if t == "SET_ATTITUDE_TARGET":
            if (m.type_mask != TYPE_MASK_EXPECTED or m.target_system != 1
                    or not all(math.isfinite(c) for c in m.q)
                    or not 0.0 <= m.thrust <= 1.0):
                self.s["bad_setpoints"] += 1
                return
            n = math.sqrt(sum(c * c for c in m.q))
            q = tuple(c / n for c in m.q)
            self.sp = (q, m.thrust, m.body_yaw_rate)
            self.sp_time_us = self.now_us
            self.sp_boot_ms = m.time_boot_ms
            self.s["setpoints"] += 1
            if self.s["arm_requests"] == 0:
                self.s["setpoints_before_arm_request"] += 1
        elif t == "COMMAND_LONG":
            if m.target_system != 1:
                return
            if m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                self.s["arm_requests"] += 1
                if self.s["first_arm_request_s"] is None:
                    self.s["first_arm_request_s"] = self.now_us * 1e-6
                if m.param1 == 1.0:
                    self.change(True, self.custom_mode)
                    self.ack(m, mavlink2.MAV_RESULT_ACCEPTED)
                elif m.param1 == 0.0:
                    self.change(False, self.custom_mode)
                    self.ack(m, mavlink2.MAV_RESULT_ACCEPTED)
                else:
                    self.ack(m, mavlink2.MAV_RESULT_DENIED)
            elif m.command == mavlink2.MAV_CMD_DO_SET_MODE:
                self.s["mode_requests"] += 1
                main = int(m.param2)
                fresh = (self.sp_time_us is not None
                         and self.now_us - self.sp_time_us <= 500_000)
                if int(m.param1) & CUSTOM and main == MAIN_OFFBOARD and fresh:
                    self.change(self.armed, OFFBOARD_MODE)
                    self.ack(m, mavlink2.MAV_RESULT_ACCEPTED)
                elif int(m.param1) & CUSTOM and main == MAIN_AUTO:
                    self.change(self.armed, HOLD_MODE)
                    self.ack(m, mavlink2.MAV_RESULT_ACCEPTED)
                else:
                    self.ack(m, mavlink2.MAV_RESULT_DENIED)
            else:
                self.ack(m, mavlink2.MAV_RESULT_UNSUPPORTED)
        else:
            self.s["other_msgs"][t] = self.s["other_msgs"].get(t, 0) + 1

    def poll(self):
        while True:
            try:
                data, _ = self.udp.recvfrom(65536)
            except BlockingIOError:
                return
            for m in self.mav.parse_buffer(data) or []:
                self.handle(m)

    def tick(self, now_us):
        self.now_us = now_us
        self.poll()
        if (self.armed and self.offboard() and self.sp_time_us is not None
                and now_us - self.sp_time_us > 1_000_000):
            self.s["offboard_losses"] += 1
            self.change(self.armed, HOLD_MODE)
        if self.last_hb_us is None or now_us - self.last_hb_us >= 1_000_000:
            self.last_hb_us = now_us
            base = CUSTOM | (ARMED if self.armed else 0)
            state = mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY
            self.send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
                self.custom_mode, state, 3))
            self.s["heartbeats_sent"] += 1


def main():
    sim = sys.argv[1]
    bind_port, bridge_port = (int(a) for a in sys.argv[2:4])
    kick_us = int(float(sys.argv[4]) * 1e6) if len(sys.argv) > 4 else None
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", bind_port))
    udp.setblocking(False)
    veh = Vehicle(udp, ("127.0.0.1", bridge_port))
    link = connect(sim)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    q_att = None  # NED/FRD
    answered = armed_answers = 0
    outer_ticks = fresh_at_outer_tick = 0
    while True:
        data = link.recv()
        if not data:
            break
        for m in mav.parse_buffer(data) or []:
            t = m.get_type()
            if t == "HIL_STATE_QUATERNION":
                q_att = tuple(m.attitude_quaternion)
            elif t == "HIL_SENSOR":
                veh.tick(m.time_usec)
                if kick_us is not None and m.time_usec >= kick_us and veh.offboard():
                    kick_us = None
                    veh.s["kicked_s"] = m.time_usec * 1e-6
                    veh.change(veh.armed, HOLD_MODE)
                # The bridge's outer loop runs at 50 Hz: at each 20 ms tick the setpoint computed
                # from this very state must already be here.
                if m.time_usec % 20_000 == 0 and veh.sp is not None:
                    outer_ticks += 1
                    fresh_at_outer_tick += int(veh.sp_boot_ms == m.time_usec // 1000)
                u = [0.0] * 4
                target = None
                if veh.engaged():
                    target = veh.sp
                elif veh.armed and q_att is not None:
                    # HOLD: level at the current heading, thrust m g.
                    w, x, y, z = q_att
                    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
                    level = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
                    target = (level, (MASS * G - T_MIN) / (T_MAX - T_MIN), 0.0)
                if target is not None and q_att is not None:
                    q_sp, thrust_norm, yaw_rate_sp = target
                    qe = qmul(qconj(q_att), q_sp)
                    if qe[0] < 0:
                        qe = tuple(-c for c in qe)
                    e = (2 * qe[1], 2 * qe[2], 2 * qe[3])
                    wn, zeta = 15.0, 0.7
                    tr = IXX * (wn * wn * e[0] - 2 * zeta * wn * m.xgyro)
                    tp = IYY * (wn * wn * e[1] - 2 * zeta * wn * m.ygyro)
                    ty = IZZ * (4.0 * e[2] + 4.0 * (yaw_rate_sp - m.zgyro))
                    u = mix(T_MIN + thrust_norm * (T_MAX - T_MIN), tr, tp, ty)
                mode = ARMED if veh.armed else 0
                armed_answers += int(veh.armed)
                msg = mavlink2.MAVLink_hil_actuator_controls_message(
                    m.time_usec, u + [0.0] * 12, mode, 0)
                link.send(msg.pack(mav))
                answered += 1
    out = dict(veh.s)
    out.update({"answered": answered, "armed_answers": armed_answers,
                "outer_ticks": outer_ticks, "fresh_at_outer_tick": fresh_at_outer_tick,
                "final_armed": veh.armed, "final_offboard": veh.offboard()})
    print(json.dumps(out))


main()
