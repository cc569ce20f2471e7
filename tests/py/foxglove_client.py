"""A client of the Foxglove WebSocket protocol (subprotocol foxglove.sdk.v1), written from the
protocol's specification with the `websockets` package: it connects to a live run, subscribes
to topics and counts what arrives; prints one JSON object.

usage:
  foxglove_client.py listen <url> <seconds> <topic>...   subscribe and count for <seconds>
  foxglove_client.py stall <url> <seconds>               subscribe to every topic, then read
                                                         nothing for <seconds>

The client retries the connection for up to 30 s (the run may not have started its server yet).
"""

import asyncio
import json
import struct
import sys
import time

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


async def connect(url):
    deadline = time.monotonic() + 30
    while True:
        try:
            return await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


async def advertised(ws, want, timeout):
    """Reads control messages until every topic in `want` is advertised; returns topic -> id."""
    channels = {}
    server_info = None
    deadline = time.monotonic() + timeout
    while not want <= channels.keys():
        msg = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
        if isinstance(msg, bytes):
            continue
        m = json.loads(msg)
        if m.get("op") == "serverInfo":
            server_info = m
        elif m.get("op") == "advertise":
            for c in m["channels"]:
                channels[c["topic"]] = c
    return channels, server_info


async def listen(url, seconds, topics):
    ws = await connect(url)
    channels, info = await advertised(ws, set(topics), 30)
    subs = {i + 1: t for i, t in enumerate(topics)}
    await ws.send(json.dumps({
        "op": "subscribe",
        "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()],
    }))
    counts = {t: 0 for t in topics}
    first = {}
    last = {}
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        try:
            msg = await asyncio.wait_for(ws.recv(), 0.5)
        except asyncio.TimeoutError:
            continue
        except websockets.ConnectionClosed:
            break
        if not isinstance(msg, bytes) or msg[0] != MESSAGE_DATA:
            continue
        sub, log_time = struct.unpack_from("<IQ", msg, 1)
        topic = subs.get(sub)
        if topic is None:
            continue
        counts[topic] += 1
        first.setdefault(topic, log_time)
        last[topic] = log_time
    elapsed = time.monotonic() - t0
    await ws.close()
    print(json.dumps({
        "server": (info or {}).get("name"),
        "schemas": {t: channels[t].get("schemaName") for t in topics},
        "counts": counts,
        "first_log_time": first,
        "last_log_time": last,
        "seconds": elapsed,
    }))


async def stall(url, seconds):
    ws = await connect(url)
    channels, _ = await advertised(ws, {"/state"}, 30)
    await ws.send(json.dumps({
        "op": "subscribe",
        "subscriptions": [{"id": i + 1, "channelId": c["id"]} for i, c in enumerate(channels.values())],
    }))
    # Read nothing more: the server's queue for this client fills and the TCP window closes.
    await asyncio.sleep(seconds)
    print(json.dumps({"subscribed": len(channels)}))
    ws.transport.abort()


def main():
    mode, url, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    if mode == "listen":
        asyncio.run(listen(url, seconds, sys.argv[4:]))
    elif mode == "stall":
        asyncio.run(stall(url, seconds))
    else:
        sys.exit(f"unknown mode {mode}")


if __name__ == "__main__":
    main()
