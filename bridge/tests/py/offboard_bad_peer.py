"""An offboard client written with pymavlink that feeds the bridge's vehicle link bad input
between good commands, and records what the vehicle answers.

Usage: offboard_bad_peer.py LISTEN_PORT VEHICLE_PORT
Waits for the vehicle's HEARTBEAT on 127.0.0.1:LISTEN_PORT, then sends (to VEHICLE_PORT, one
datagram each): garbage, a CRC-corrupted frame, an unknown message id, three invalid
SET_ATTITUDE_TARGETs (NaN quaternion, zero quaternion, infinite thrust), OFFBOARD (expect
DENIED: no valid setpoint yet), a valid target with thrust 1.5 (clamped), a rate-only target
(unsupported), ARM, OFFBOARD, REQUEST_MESSAGE (expect UNSUPPORTED), an ARM addressed to
system 9 (expect silence), HOLD as a MAVLink 1 frame, and a truncated frame. Prints one JSON
line: {"acks": [[command, result], ...], "heartbeats": [[base_mode, custom_mode, type,
autopilot], ...]}.
"""
import json
import math
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402
from pymavlink.dialects.v10 import common as mavlink1  # noqa: E402


def main():
    listen, vehicle = int(sys.argv[1]), int(sys.argv[2])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", listen))
    sock.settimeout(0.05)
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    mav = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    mav1 = mavlink1.MAVLink(None, srcSystem=245, srcComponent=190)
    to = ("127.0.0.1", vehicle)
    acks, heartbeats = [], []

    def pump(seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK":
                    acks.append([m.command, m.result])
                elif m.get_type() == "HEARTBEAT":
                    heartbeats.append([m.base_mode, m.custom_mode, m.type, m.autopilot])

    t_end = time.monotonic() + 20
    while not heartbeats:
        if time.monotonic() > t_end:
            raise SystemExit("no HEARTBEAT from the vehicle")
        pump(0.1)

    def send(msg):
        sock.sendto(bytes(msg.pack(mav)), to)
        pump(0.05)

    def target(q, thrust, mask=7, target_system=1):
        return mavlink2.MAVLink_set_attitude_target_message(
            0, target_system, 1, mask, q, 0.0, 0.0, 0.0, thrust)

    def command(cmd, p1=0.0, p2=0.0, p3=0.0, target_system=1):
        return mavlink2.MAVLink_command_long_message(
            target_system, 1, cmd, 0, p1, p2, p3, 0.0, 0.0, 0.0, 0.0)

    hb = bytearray(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))
    sock.sendto(b"\x00\x11\x22garbage", to)
    bad_crc = bytearray(hb)
    bad_crc[-1] ^= 0xFF
    sock.sendto(bytes(bad_crc), to)
    unknown = bytearray(hb)
    unknown[7], unknown[8] = 0xAB, 0xCD
    sock.sendto(bytes(unknown), to)
    pump(0.05)
    send(target([math.nan, 0.0, 0.0, 0.0], 0.5))
    send(target([0.0, 0.0, 0.0, 0.0], 0.5))
    send(target([1.0, 0.0, 0.0, 0.0], math.inf))
    send(command(176, 1.0, 6.0))            # OFFBOARD: DENIED (no valid setpoint yet)
    send(target([1.0, 0.0, 0.0, 0.0], 1.5))  # clamped to 1
    send(target([1.0, 0.0, 0.0, 0.0], 0.5, mask=128))  # rate-only: unsupported
    send(command(400, 1.0))                  # ARM: ACCEPTED
    send(command(176, 129.0, 6.0))           # OFFBOARD: ACCEPTED
    send(command(512, 148.0))                # REQUEST_MESSAGE: UNSUPPORTED
    send(command(400, 0.0, target_system=9))  # not for this vehicle: no answer
    v1 = mavlink1.MAVLink_command_long_message(1, 1, 176, 0, 1.0, 4.0, 3.0, 0, 0, 0, 0)
    sock.sendto(bytes(v1.pack(mav1)), to)    # HOLD over MAVLink 1: ACCEPTED
    sock.sendto(bytes(hb[:-4]), to)          # truncated
    pump(1.5)                                # a HEARTBEAT in HOLD, armed
    print(json.dumps({"acks": acks, "heartbeats": heartbeats}), flush=True)


main()
