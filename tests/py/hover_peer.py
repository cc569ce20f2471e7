"""A stand-in for PX4 on the simulator link, with an attitude and altitude controller of its
own: connects to the bridge's TCP server (or is the far end of its serial port), reads
HIL_SENSOR (gyro, FRD) and
HIL_STATE_QUATERNION (attitude NED/FRD, velocity, altitude), and answers every HIL_SENSOR with
one HIL_ACTUATOR_CONTROLS (strict lockstep, PX4 quad-X motor order) that holds the vehicle
level at 1 m above its start. Written against pymavlink only, independently of the rig.

Usage: hover_peer.py PORT|pty:PATH [CLOSE_AT_S [reconnect]]
With pty:PATH the peer is a flight controller on USB serial, the far end of the bridge's serial
port (peer_link.py).
With HOVER_PEER_KEY (64 hex digits) in the environment the peer signs its frames with that
MAVLink 2 key and accepts only frames signed with it (pymavlink's own signing; a frame that
fails is counted as `bad_data`).
Prints one JSON summary line; exits 0 when the bridge closes. With CLOSE_AT_S the peer closes
its link at the first HIL_SENSOR at or after that simulated time (an autopilot that goes away);
with `reconnect` it connects again at once and flies on (on pty: the board unplugged, its
device gone for 0.2 s, then plugged in again as a new device behind the same PATH).
The summary counts what the peer sent and read (frames_tx, bytes_tx, bytes_rx), to set
against the bridge's link-stats.json.
"""
import json
import math
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from peer_link import connect  # noqa: E402

# The rig's default vehicle (configs/helix-calm.toml).
MASS, G = 1.0, 9.8
IXX, IYY, IZZ = 4.0e-3, 4.0e-3, 8.4e-3
B, D, ARM = 2.72e-5, 1.0e-6, 0.2 / math.sqrt(2.0)
W_MAX = 500.0
ARMED = 128


def euler(w, x, y, z):
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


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


def new_mav():
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    key = os.environ.get("HOVER_PEER_KEY")
    if key:
        # what pymavlink's mavutil.setup_signing does, for a bare MAVLink object
        mav.signing.secret_key = bytes.fromhex(key)
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = int((time.time() - 1420070400) * 100 * 1000)
        mav.robust_parsing = True
    return mav


def main():
    where = sys.argv[1]
    close_at_us = float(sys.argv[2]) * 1e6 if len(sys.argv) > 2 else None
    reconnect = len(sys.argv) > 3 and sys.argv[3] == "reconnect"
    closed = 0
    link = connect(where)
    mav = new_mav()
    att = None           # (roll, pitch, yaw) NED/FRD
    alt0 = None
    alt = vz_up = 0.0
    yaw_hold = None
    answered = 0
    counts = {}
    sent = {"frames_tx": 0, "bytes_tx": 0, "bytes_rx": 0}

    def summary():
        return json.dumps(dict({"answered": answered, "counts": counts, "closed": closed}, **sent))

    while True:
        data = link.recv()
        if not data:
            break
        sent["bytes_rx"] += len(data)
        for m in mav.parse_buffer(data) or []:
            t = m.get_type()
            counts[t] = counts.get(t, 0) + 1
            if t == "HIL_STATE_QUATERNION":
                q = m.attitude_quaternion
                att = euler(q[0], q[1], q[2], q[3])
                alt = m.alt * 1e-3
                vz_up = -m.vz * 1e-2
                if alt0 is None:
                    alt0 = alt
                if yaw_hold is None:
                    yaw_hold = att[2]
            elif t == "HIL_SENSOR" and close_at_us is not None and m.time_usec >= close_at_us:
                close_at_us = None
                closed += 1
                link.close()
                if not reconnect:
                    print(summary())
                    return
                link.reopen()
                mav = new_mav()
                break
            elif t == "HIL_SENSOR":
                p, q_, r = m.xgyro, m.ygyro, m.zgyro
                if att is None:
                    u = [0.0] * 4
                else:
                    roll, pitch, yaw = att
                    wn, zeta = 15.0, 0.7
                    tr = IXX * (wn * wn * (0.0 - roll) - 2 * zeta * wn * p)
                    tp = IYY * (wn * wn * (0.0 - pitch) - 2 * zeta * wn * q_)
                    ty = IZZ * (4.0 * wrap(yaw_hold - yaw) - 4.0 * r)
                    az = 4.0 * ((alt0 + 1.0) - alt) - 3.0 * vz_up
                    thrust = MASS * (G + az) / max(0.5, math.cos(roll) * math.cos(pitch))
                    u = mix(thrust, tr, tp, ty)
                msg = mavlink2.MAVLink_hil_actuator_controls_message(
                    m.time_usec, u + [0.0] * 12, ARMED, 0)
                frame = msg.pack(mav)
                link.send(frame)
                sent["frames_tx"] += 1
                sent["bytes_tx"] += len(frame)
                answered += 1
    print(summary())


main()
