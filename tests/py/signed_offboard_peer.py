"""An offboard client written with pymavlink that flies the rig over a MAVLink 2 signed link,
after three others have tried to take it, and tries a replay at the end.

Usage: signed_offboard_peer.py VEHICLE_PORT KEY_HEX
All on 127.0.0.1, each client on a socket (and so a port) of its own, sending to VEHICLE_PORT:

1. `unsigned` (no signing) sends HEARTBEAT, ARM, OFFBOARD and attitude targets for 1.5 s;
2. `wrong-key` (signing with another key) does the same for 1.5 s;
3. `pilot` (signing with KEY_HEX, pymavlink's own signing: it signs what it sends and checks
   what it reads) waits for the vehicle's HEARTBEAT, streams level attitude targets with an
   altitude loop of its own on LOCAL_POSITION_NED, arms, switches to OFFBOARD, climbs to
   1.5 m and holds it; meanwhile
4. `intruder` (signing with the right key, system 254) sends a 20 deg roll target for 1 s;
5. `pilot` descends, lands and disarms, then sends the signed ARM frame it sent before, byte
   for byte (a replay), and watches the vehicle's HEARTBEAT for 1.5 s.

Prints one JSON line with what each client received and what the pilot saw; exits 0 iff the
pilot's own steps (HEARTBEAT, ARM and OFFBOARD accepted, climb, landing, DISARM accepted)
succeeded. The checks of what the vehicle did with the others are the test's, from the rig's
own records.
"""
import json
import math
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

# The rig's default vehicle: thrust t in [0, 1] is t * 27.2 N; mass 1 kg.
MASS, G, T_MAX = 1.0, 9.8, 27.2
EPOCH_2015 = 1420070400
ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED


def setup_signing(mav, key, link_id):
    """What pymavlink's mavutil.setup_signing does, for a bare MAVLink object."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = int((time.time() - EPOCH_2015) * 100 * 1000)


class Client:
    def __init__(self, name, vehicle_port, key=None, system=255):
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.to = ("127.0.0.1", vehicle_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            setup_signing(self.mav, key, 0)
        self.received = 0
        self.bad = 0
        self.acks = []
        self.heartbeats = []
        self.z_up = 0.0
        self.vz_up = 0.0
        self.roll_deg = 0.0

    def send(self, msg):
        data = bytes(msg.pack(self.mav))
        self.sock.sendto(data, self.to)
        return data

    def pump(self):
        while True:
            try:
                data = self.sock.recv(65536)
            except (socket.timeout, BlockingIOError):
                return
            for m in self.mav.parse_buffer(data) or []:
                t = m.get_type()
                if t == "BAD_DATA":
                    self.bad += 1
                    continue
                self.received += 1
                if t == "COMMAND_ACK":
                    self.acks.append([m.command, m.result])
                elif t == "HEARTBEAT":
                    self.heartbeats.append(m.base_mode)
                elif t == "LOCAL_POSITION_NED":
                    self.z_up, self.vz_up = -m.z, -m.vz
                elif t == "ATTITUDE":
                    self.roll_deg = math.degrees(m.roll)

    def heartbeat(self):
        return self.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))

    def command(self, cmd, p1=0.0, p2=0.0):
        return self.send(mavlink2.MAVLink_command_long_message(
            1, 1, cmd, 0, p1, p2, 0.0, 0.0, 0.0, 0.0, 0.0))

    def target(self, roll_deg, thrust):
        r = math.radians(roll_deg) / 2.0
        q = [math.cos(r), math.sin(r), 0.0, 0.0]
        return self.send(mavlink2.MAVLink_set_attitude_target_message(
            0, 1, 1, 7, q, 0.0, 0.0, 0.0, thrust))


def attack(client, seconds):
    """HEARTBEAT, ARM, OFFBOARD and a climbing attitude target at 10 Hz."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        client.heartbeat()
        client.target(0.0, 0.6)
        client.command(400, 1.0)           # ARM
        client.command(176, 129.0, 6.0)    # OFFBOARD
        client.pump()
        time.sleep(0.1)
    client.pump()


def main():
    vehicle_port, key = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
    out = {"ok": False, "steps": []}
    unsigned = Client("unsigned", vehicle_port)
    wrong = Client("wrong-key", vehicle_port, key=bytes(b ^ 0x5A for b in key))
    attack(unsigned, 1.5)
    attack(wrong, 1.5)

    pilot = Client("pilot", vehicle_port, key=key)
    intruder = Client("intruder", vehicle_port, key=key, system=254)
    state = {"z_ref": 0.0, "z_rate": 0.0, "arm_frame": None}

    def step(name, ok, **info):
        out["steps"].append(dict(name=name, ok=bool(ok), **info))
        print("signed_offboard_peer: %s %s %s" % (name, "ok" if ok else "FAILED", info),
              file=sys.stderr, flush=True)
        if not ok:
            raise RuntimeError(name)

    def fly(seconds, until=None, roll_watch=None):
        """Streams level targets at 20 Hz with an altitude PD loop; a HEARTBEAT each second."""
        t_end = time.monotonic() + seconds
        next_hb = 0.0
        while time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_hb:
                pilot.heartbeat()
                next_hb = now + 1.0
            state["z_ref"] = max(0.0, state["z_ref"] + state["z_rate"] / 20.0)
            a_up = 2.0 * (state["z_ref"] - pilot.z_up) + 2.5 * (state["z_rate"] - pilot.vz_up)
            thrust = max(0.0, min(0.9, MASS * (G + a_up) / T_MAX))
            if state["z_ref"] == 0.0 and pilot.z_up < 0.05:
                thrust = 0.0
            pilot.target(0.0, thrust)
            if roll_watch is not None:
                intruder.target(20.0, 0.6)
                intruder.pump()
                roll_watch.append(abs(pilot.roll_deg))
            pilot.pump()
            if until is not None and until():
                return True
            time.sleep(0.05)
        return until is None

    try:
        t_end = time.monotonic() + 10
        while not pilot.heartbeats and time.monotonic() < t_end:
            pilot.heartbeat()
            time.sleep(0.1)
            pilot.pump()
        step("heartbeat", pilot.heartbeats, base_mode=pilot.heartbeats[:1])
        step("disarmed_before", not pilot.heartbeats[-1] & ARMED)
        fly(1.0)
        state["arm_frame"] = pilot.command(400, 1.0)
        fly(0.3)
        step("arm", [400, 0] in pilot.acks, acks=pilot.acks)
        pilot.command(176, 129.0, 6.0)
        fly(0.3)
        step("offboard", [176, 0] in pilot.acks, acks=pilot.acks)
        state["z_rate"] = 0.75
        fly(2.0)
        state["z_rate"] = 0.0
        state["z_ref"] = 1.5
        step("climbed", fly(6.0, until=lambda: abs(pilot.z_up - 1.5) < 0.1), z=pilot.z_up)
        rolls = []
        fly(1.0, roll_watch=rolls)
        fly(1.0)
        out["intruder_max_roll_deg"] = max(rolls) if rolls else None
        step("held", abs(pilot.z_up - 1.5) < 0.2, z=pilot.z_up)
        state["z_rate"] = -0.5
        step("landed", fly(8.0, until=lambda: pilot.z_up < 0.03), z=pilot.z_up)
        state["z_rate"] = 0.0
        fly(0.5)
        pilot.command(400, 0.0)
        fly(0.3)
        step("disarm", pilot.acks[-1:] == [[400, 0]], acks=pilot.acks)
        acks_before = len(pilot.acks)
        pilot.sock.sendto(state["arm_frame"], pilot.to)   # the replay
        hb_before = len(pilot.heartbeats)
        fly(1.5)
        out["replay_acks"] = pilot.acks[acks_before:]
        out["heartbeats_after_replay"] = pilot.heartbeats[hb_before:]
        out["ok"] = True
    except RuntimeError as e:
        out["error"] = str(e)
    for c in (unsigned, wrong, intruder, pilot):
        c.pump()
        out[c.name] = {"received": c.received, "bad_from_vehicle": c.bad, "acks": c.acks}
    out["pilot_good_signatures"] = pilot.mav.signing.goodsig_count
    out["pilot_bad_signatures"] = pilot.mav.signing.badsig_count
    print(json.dumps(out), flush=True)
    sys.exit(0 if out["ok"] else 1)


main()
