"""Plays PX4's simulator side against the bridge: connects to its TCP server, checks every
HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION against the truth the Rust test generates (same
formula, recomputed here independently), and answers each HIL_SENSOR with one
HIL_ACTUATOR_CONTROLS (strict lockstep), stamped with the sensor's time.

Usage: px4_peer.py PORT STEPS [--bad]   (--bad: inject garbage, truncated, bad-CRC,
unknown-id and NaN frames, and drop the connection once and reconnect)
Prints one JSON summary line on stdout; exit code 0 if every check passed.
"""
import json
import math
import os
import socket
import struct
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

G = 9.8
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0
ARMED = 128


def truth(t_us):
    """Must match `truth_at` in bridge/tests/pymavlink.rs."""
    t = t_us * 1e-6
    pos = [1.0 + 0.5 * t, -2.0 + 0.25 * t, 3.0 + 0.1 * t]  # ENU
    vel = [0.5, 0.25, 0.1]
    acc = [0.0, 0.0, 0.0]
    roll, pitch, yaw = 0.2, -0.1, 0.3 + 0.5 * t  # FLU->ENU, ZYX
    rates = [0.1, 0.2, 0.3]
    return pos, vel, acc, (roll, pitch, yaw), rates


def rot_zyx(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch),
                              math.sin(pitch), math.cos(yaw), math.sin(yaw))
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def transpose(a):
    return [[a[j][i] for j in range(3)] for i in range(3)]


def apply(a, v):
    return [sum(a[i][k] * v[k] for k in range(3)) for i in range(3)]


def quat_to_rot(w, x, y, z):
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


P = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]  # ENU -> NED
D = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # FRD -> FLU (and back)


class Checker:
    def __init__(self):
        self.errors = []
        self.counts = {"HIL_SENSOR": 0, "HIL_GPS": 0, "HIL_STATE_QUATERNION": 0}
        self.groups = {"mag": 0, "baro": 0}
        self.last_t = None

    def close(self, what, got, want, tol):
        if not (abs(got - want) <= tol):
            if len(self.errors) < 20:
                self.errors.append("%s: got %r want %r" % (what, got, want))

    def sensor(self, m):
        self.counts["HIL_SENSOR"] += 1
        pos, vel, acc, (r, p, y), rates = truth(m.time_usec)
        R = rot_zyx(r, p, y)  # FLU -> ENU
        f_world = [acc[0], acc[1], acc[2] + G]
        f_flu = apply(transpose(R), f_world)
        f_frd = apply(D, f_flu)
        for name, got, want in zip(("xacc", "yacc", "zacc"), (m.xacc, m.yacc, m.zacc), f_frd):
            self.close(name, got, want, 1e-4)
        w_frd = apply(D, rates)
        for name, got, want in zip(("xgyro", "ygyro", "zgyro"), (m.xgyro, m.ygyro, m.zgyro), w_frd):
            self.close(name, got, want, 1e-6)
        f = m.fields_updated
        if f & 0x3F != 0x3F:
            self.errors.append("IMU fields not set: %#x" % f)
        for name, mask in (("mag", 0x1C0), ("baro", 0x1E00)):
            if f & mask not in (0, mask):
                self.errors.append("%s group split: %#x" % (name, f))
            if f & mask == mask:
                self.groups[name] += 1
        if f & 0x1C0:
            n = math.sqrt(m.xmag ** 2 + m.ymag ** 2 + m.zmag ** 2)
            self.close("|mag|", n, 0.4796, 1e-4)
        if f & 0x1E00:
            h = ALT0 + pos[2]
            p_hpa = 1013.25 * (1 - 0.0065 * h / 288.15) ** 5.255877
            self.close("abs_pressure", m.abs_pressure, p_hpa, 1e-3)
            self.close("pressure_alt", m.pressure_alt, h, 1e-2)
        if self.last_t is not None and m.time_usec - self.last_t != 4000:
            self.errors.append("HIL_SENSOR time step %d" % (m.time_usec - self.last_t))
        self.last_t = m.time_usec

    def gps(self, m):
        self.counts["HIL_GPS"] += 1
        pos, vel, *_ = truth(m.time_usec)
        ned = apply(P, pos)
        vned = apply(P, vel)
        lat = LAT0 + math.degrees(ned[0] / 6378137.0)
        lon = LON0 + math.degrees(ned[1] / (6378137.0 * math.cos(math.radians(LAT0))))
        self.close("lat degE7", m.lat, lat * 1e7, 10)  # ~1 mm per unit; radii differ < 0.3 %
        self.close("lon degE7", m.lon, lon * 1e7, 10)
        self.close("alt mm", m.alt, (ALT0 - ned[2]) * 1000, 1)
        for name, got, want in zip(("vn", "ve", "vd"), (m.vn, m.ve, m.vd), vned):
            self.close(name, got, want * 100, 1)
        if m.fix_type != 3 or m.satellites_visible < 6:
            self.errors.append("fix %d sats %d" % (m.fix_type, m.satellites_visible))

    def state(self, m):
        self.counts["HIL_STATE_QUATERNION"] += 1
        _, vel, _, (r, p, y), rates = truth(m.time_usec)
        want = matmul(matmul(P, rot_zyx(r, p, y)), D)  # FRD -> NED
        got = quat_to_rot(*m.attitude_quaternion)
        for i in range(3):
            for j in range(3):
                self.close("R[%d][%d]" % (i, j), got[i][j], want[i][j], 1e-5)
        vned = apply(P, vel)
        for name, g, w in zip(("vx", "vy", "vz"), (m.vx, m.vy, m.vz), vned):
            self.close(name, g, w * 100, 1)


def controls_for(t_us):
    """Must match `controls_at` in bridge/tests/pymavlink.rs."""
    k = t_us // 4000
    return [0.1 + 0.001 * (k % 100), 0.2, 0.3, 0.4]


def connect(port):
    for _ in range(200):
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return s
        except OSError:
            time.sleep(0.02)
    raise SystemExit("cannot connect to 127.0.0.1:%d" % port)


def main():
    port, steps = int(sys.argv[1]), int(sys.argv[2])
    bad = "--bad" in sys.argv
    sock = connect(port)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    chk = Checker()
    answered = 0
    reconnected = False
    injected = {}
    t0 = time.monotonic()
    while answered < steps:
        data = sock.recv(65536)
        if not data:
            break
        for m in mav.parse_buffer(data) or []:
            t = m.get_type()
            if t == "HIL_SENSOR":
                chk.sensor(m)
                if bad and answered == 10:
                    # garbage, truncated frame, bad CRC, unknown id, NaN controls
                    good = mavlink2.MAVLink_hil_actuator_controls_message(
                        m.time_usec, [0.5] * 16, ARMED, 0).pack(mav)
                    sock.sendall(b"\x00\x13garbage\xff\x42")
                    injected["garbage"] = 1
                    bad_crc = bytearray(good)
                    bad_crc[-1] ^= 0xFF
                    sock.sendall(bytes(bad_crc))
                    injected["bad_crc"] = 1
                    unk = bytearray(good)
                    unk[7], unk[8], unk[9] = 0x39, 0x30, 0x00  # id 12345
                    sock.sendall(bytes(unk))
                    injected["unknown_id"] = 1
                    nan = mavlink2.MAVLink_hil_actuator_controls_message(
                        m.time_usec, [float("nan")] * 16, ARMED, 0).pack(mav)
                    sock.sendall(nan)
                    injected["nan"] = 1
                    sock.sendall(bytes(good[:9]))  # truncated: its tail never comes
                    injected["truncated"] = 1
                if bad and answered == 20 and not reconnected:
                    # drop the link mid-step and come back; the bridge re-sends after a timeout
                    sock.close()
                    time.sleep(0.05)
                    sock = connect(port)
                    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
                    reconnected = True
                    injected["reconnect"] = 1
                    break
                msg = mavlink2.MAVLink_hil_actuator_controls_message(
                    m.time_usec, controls_for(m.time_usec) + [0.0] * 12, ARMED, 0)
                sock.sendall(msg.pack(mav))
                answered += 1
            elif t == "HIL_GPS":
                chk.gps(m)
            elif t == "HIL_STATE_QUATERNION":
                chk.state(m)
    dt = time.monotonic() - t0
    print(json.dumps({
        "answered": answered, "seconds": dt, "steps_per_s": answered / dt if dt > 0 else 0,
        "counts": chk.counts, "groups": chk.groups, "errors": chk.errors,
        "injected": injected,
    }))
    sock.close()
    sys.exit(0 if not chk.errors else 1)


main()
