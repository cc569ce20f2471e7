"""A real MAVSDK offboard client for the bridge's `offboard` mode, written against MAVSDK's
gRPC API only (package `mavsdk-grpc`: `mavsdk_grpc.System()` starts the `mavsdk_server` binary
the wheel ships), independently of the rig.

It connects to the vehicle, waits for telemetry, arms, streams attitude setpoints, starts
OFFBOARD and flies: climb to 1.5 m and hold it (its own altitude loop on LOCAL_POSITION_NED,
thrust through SET_ATTITUDE_TARGET), a roll step of +10 deg, a pitch step of +8 deg (PX4 NED/FRD
angles), level again, hold a point 1 m north of where it is (SET_POSITION_TARGET_LOCAL_NED,
flown by the rig's own outer-loop controller), stop offboard (HOLD: the rig's inner-loop
failsafe holds level at hover thrust), start it again, descend until MAVSDK reports the
vehicle landed, and disarm. Every
MAVSDK result (arm, offboard start, flight mode, armed state, landed state) is recorded.

Usage: offboard_peer.py LISTEN_PORT GRPC_PORT
Prints one JSON line: {"ok": bool, "steps": [...], "error": str | null, ...}; exits 0 iff every
step succeeded.
"""
import asyncio
import json
import math
import sys
import time

from mavsdk_grpc import System
from mavsdk_grpc.offboard import Attitude, OffboardError, PositionNedYaw
from mavsdk_grpc.action import ActionError

# The rig's default vehicle (configs/helix-calm.toml): mass, gravity, maximum collective thrust
# 4 b w_max^2 = 4 * 2.72e-5 * 500^2 = 27.2 N. The bridge maps thrust t in [0, 1] to t * 27.2 N.
MASS, G, T_MAX = 1.0, 9.8, 27.2
HOVER_T = MASS * G / T_MAX

LOOP_HZ = 20.0
ALTITUDE_M = 1.5
ROLL_STEP_DEG = 10.0
PITCH_STEP_DEG = 8.0


class Peer:
    def __init__(self):
        self.z_up = 0.0      # from LOCAL_POSITION_NED, up positive
        self.north = self.east = 0.0
        self.vz_up = 0.0
        self.yaw_deg = None  # from ATTITUDE (NED heading)
        self.roll_deg = 0.0
        self.pitch_deg = 0.0
        self.position_msgs = 0
        self.landed = None
        self.armed = None
        self.flight_mode = None
        self.steps = []
        self.t0 = time.monotonic()

    def step(self, name, ok, **info):
        self.steps.append(dict(name=name, ok=bool(ok), t_s=round(time.monotonic() - self.t0, 3), **info))
        print("offboard_peer: %s %s %s" % (name, "ok" if ok else "FAILED", info), file=sys.stderr, flush=True)
        if not ok:
            raise RuntimeError("step %s failed: %s" % (name, info))


async def watch_position(drone, peer):
    async for pv in drone.telemetry.position_velocity_ned():
        peer.z_up = -pv.position.down_m
        peer.north, peer.east = pv.position.north_m, pv.position.east_m
        peer.vz_up = -pv.velocity.down_m_s
        peer.position_msgs += 1


async def watch_attitude(drone, peer):
    async for a in drone.telemetry.attitude_euler():
        peer.yaw_deg = a.yaw_deg
        peer.roll_deg = a.roll_deg
        peer.pitch_deg = a.pitch_deg


async def watch_armed(drone, peer):
    async for a in drone.telemetry.armed():
        peer.armed = a


async def watch_mode(drone, peer):
    async for m in drone.telemetry.flight_mode():
        peer.flight_mode = str(m)


async def watch_landed(drone, peer):
    async for s in drone.telemetry.landed_state():
        peer.landed = str(s)


async def until(what, timeout_s, cond):
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise RuntimeError("timed out after %.0f s waiting for %s" % (timeout_s, what))
        await asyncio.sleep(0.02)


async def fly(drone, peer, seconds, z_ref, roll_deg, pitch_deg, yaw_deg, z_rate=0.0, stop=None):
    """Streams attitude setpoints for `seconds` with an altitude PD loop of our own."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if stop is not None and stop():
            return
        z_ref += z_rate / LOOP_HZ
        a_up = 2.0 * (z_ref - peer.z_up) + 2.5 * (z_rate - peer.vz_up)
        tilt = math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg))
        thrust = max(0.0, min(0.9, MASS * (G + a_up) / max(0.5, tilt) / T_MAX))
        await drone.offboard.set_attitude(Attitude(roll_deg, pitch_deg, yaw_deg, thrust))
        await asyncio.sleep(1.0 / LOOP_HZ)


async def run(listen_port, grpc_port, peer):
    drone = System(port=grpc_port)
    await drone.connect(system_address="udpin://127.0.0.1:%d" % listen_port)

    async def connected():
        async for st in drone.core.connection_state():
            if st.is_connected:
                return
    await asyncio.wait_for(connected(), 60)
    peer.step("connected", True)
    tasks = [asyncio.ensure_future(f(drone, peer)) for f in
             (watch_position, watch_attitude, watch_armed, watch_mode, watch_landed)]
    try:
        # Telemetry flows once the rig runs: the vehicle is on the ground, level.
        await until("position telemetry", 60, lambda: peer.position_msgs >= 5 and peer.yaw_deg is not None)
        await until("landed state", 10, lambda: peer.landed is not None)
        peer.step("telemetry", abs(peer.z_up) < 0.05, z_up_m=peer.z_up, yaw_deg=peer.yaw_deg, landed=peer.landed)
        yaw = peer.yaw_deg  # hold the heading we start with

        try:
            await drone.action.arm()
            arm_ok, arm_err = True, None
        except ActionError as e:
            arm_ok, arm_err = False, str(e._result.result)
        peer.step("arm", arm_ok, error=arm_err)
        await until("armed in telemetry", 10, lambda: peer.armed is True)
        peer.step("armed_reported", True)

        # PX4's rule: the setpoint stream first, then OFFBOARD.
        for _ in range(6):
            await drone.offboard.set_attitude(Attitude(0.0, 0.0, yaw, HOVER_T))
            await asyncio.sleep(1.0 / LOOP_HZ)
        try:
            await drone.offboard.start()
            off_ok, off_err = True, None
        except OffboardError as e:
            off_ok, off_err = False, str(e._result.result)
        peer.step("offboard_start", off_ok, error=off_err)
        await until("OFFBOARD in telemetry", 10, lambda: peer.flight_mode == "OFFBOARD")
        active = await drone.offboard.is_active()
        peer.step("offboard_active", active, flight_mode=peer.flight_mode)

        await fly(drone, peer, 4.0, ALTITUDE_M, 0.0, 0.0, yaw)
        peer.step("climbed", abs(peer.z_up - ALTITUDE_M) < 0.3, z_up_m=round(peer.z_up, 3))
        await fly(drone, peer, 3.0, ALTITUDE_M, ROLL_STEP_DEG, 0.0, yaw)
        peer.step("roll_step", abs(peer.roll_deg - ROLL_STEP_DEG) < 3.0, roll_deg=round(peer.roll_deg, 2))
        await fly(drone, peer, 3.0, ALTITUDE_M, 0.0, PITCH_STEP_DEG, yaw)
        peer.step("pitch_step", abs(peer.pitch_deg - PITCH_STEP_DEG) < 3.0, pitch_deg=round(peer.pitch_deg, 2))
        await fly(drone, peer, 1.5, ALTITUDE_M, 0.0, 0.0, yaw)
        # A position target: the rig's outer loop flies to it and holds it.
        goal = (round(peer.north + 1.0, 2), round(peer.east, 2), -ALTITUDE_M)
        t_end = time.monotonic() + 8.0
        while time.monotonic() < t_end:
            await drone.offboard.set_position_ned(PositionNedYaw(goal[0], goal[1], goal[2], yaw))
            await asyncio.sleep(1.0 / LOOP_HZ)
        err = math.sqrt((peer.north - goal[0]) ** 2 + (peer.east - goal[1]) ** 2 + (-peer.z_up - goal[2]) ** 2)
        peer.step("position_hold", err < 0.3, goal_ned_m=list(goal), error_m=round(err, 3))
        # offboard.stop(): MAVSDK switches to HOLD; the setpoint stream ends, the rig's inner loop
        # holds level at hover thrust (its stale-setpoint failsafe).
        try:
            await drone.offboard.stop()
            stop_ok, stop_err = True, None
        except OffboardError as e:
            stop_ok, stop_err = False, str(e._result.result)
        peer.step("offboard_stop", stop_ok, error=stop_err)
        await until("HOLD in telemetry", 10, lambda: peer.flight_mode == "HOLD")
        z_hold = peer.z_up
        await asyncio.sleep(1.5)
        peer.step("hold", abs(peer.z_up - z_hold) < 0.3, flight_mode=peer.flight_mode,
                  z_start_m=round(z_hold, 3), z_end_m=round(peer.z_up, 3))
        # Back to OFFBOARD to land.
        for _ in range(6):
            await drone.offboard.set_attitude(Attitude(0.0, 0.0, yaw, HOVER_T))
            await asyncio.sleep(1.0 / LOOP_HZ)
        await drone.offboard.start()
        await until("OFFBOARD again", 10, lambda: peer.flight_mode == "OFFBOARD")
        peer.step("offboard_restart", True)
        # Descend at 0.5 m/s until the vehicle reports itself on the ground.
        await fly(drone, peer, 8.0, peer.z_up, 0.0, 0.0, yaw, z_rate=-0.5,
                  stop=lambda: peer.landed == "ON_GROUND")
        await until("landed", 5, lambda: peer.landed == "ON_GROUND")
        peer.step("landed", True, z_up_m=round(peer.z_up, 3))
        try:
            await drone.action.disarm()
            dis_ok, dis_err = True, None
        except ActionError as e:
            dis_ok, dis_err = False, str(e._result.result)
        peer.step("disarm", dis_ok, error=dis_err)
        await until("disarmed in telemetry", 10, lambda: peer.armed is False)
        peer.step("disarmed_reported", True)
    finally:
        for t in tasks:
            t.cancel()


def main():
    listen_port, grpc_port = int(sys.argv[1]), int(sys.argv[2])
    peer = Peer()
    error = None
    try:
        asyncio.run(asyncio.wait_for(run(listen_port, grpc_port, peer), 150))
    except BaseException as e:  # report every failure in the summary line
        error = "%s: %s" % (type(e).__name__, e)
    ok = error is None
    print(json.dumps({"ok": ok, "error": error, "steps": peer.steps,
                      "position_msgs": peer.position_msgs}), flush=True)
    sys.exit(0 if ok else 1)


main()
