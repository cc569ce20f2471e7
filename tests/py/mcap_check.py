"""Reads a run's run.mcap with the reference MCAP reader (the `mcap` package, protobuf decoded by
`mcap-protobuf-support`) and compares it with the run's trajectory.csv; prints one JSON object.

usage: mcap_check.py <run-dir> [--between TOPIC FIRST_NS LAST_NS]

Output: channels (topic -> schema, encoding, fields, count, monotonic log times), metadata, the
largest difference between every per-row channel's values and the CSV's, and the chunk sizes
(compressed / uncompressed) from the file's summary. With `--between`, also `between`: how many
messages of TOPIC have a log time in [FIRST_NS, LAST_NS] (what a live client seeing that span
should have received).
"""

import csv
import json
import math
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def same(a, b):
    """Equal as doubles, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def main():
    run = Path(sys.argv[1])
    between = None
    if len(sys.argv) == 6 and sys.argv[2] == "--between":
        between = (sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
    elif len(sys.argv) != 2:
        sys.exit(__doc__)
    in_window = 0
    with open(run / "trajectory.csv", newline="") as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]

    # What each per-row channel must hold, from the CSV row.
    def expected(topic, r):
        if topic == "/state":
            return [r["t_s"], r["x_m"], r["y_m"], r["z_m"], r["vx_m_s"], r["vy_m_s"], r["vz_m_s"],
                    r["qw"], r["qx"], r["qy"], r["qz"], r["roll_rad"], r["pitch_rad"], r["yaw_rad"],
                    r["p_rad_s"], r["q_rad_s"], r["r_rad_s"], r["state_seq"]]
        if topic == "/reference":
            return [r["t_s"], r["ref_x_m"], r["ref_y_m"], r["ref_z_m"],
                    r["ref_vx_m_s"], r["ref_vy_m_s"], r["ref_vz_m_s"]]
        if topic == "/error":
            return [r["x_m"] - r["ref_x_m"], r["y_m"] - r["ref_y_m"], r["z_m"] - r["ref_z_m"]]
        if topic == "/attitude_setpoint":
            return [r["sp_thrust_n"], r["sp_qw"], r["sp_qx"], r["sp_qy"], r["sp_qz"],
                    r["sp_roll_rad"], r["sp_pitch_rad"], r["sp_yaw_rad"], r["setpoint_source_seq"]]
        if topic == "/motors":
            return [r[f"cmd{i}_rad_s"] for i in range(1, 5)] + [r[f"rotor{i}_rad_s"] for i in range(1, 5)]
        if topic == "/wind":
            return [r["wind_x_n"], r["wind_y_n"], r["wind_z_n"]]
        if topic == "/tf":
            return [r["x_m"], r["y_m"], r["z_m"], r["qw"], r["qx"], r["qy"], r["qz"]]
        if topic == "/reference/pose":
            return [r["ref_x_m"], r["ref_y_m"], r["ref_z_m"]]
        return None

    def actual(topic, m):
        v3 = lambda v: [v.x, v.y, v.z]
        if topic == "/state":
            return ([m.t_s] + v3(m.position_m) + v3(m.velocity_m_s) + list(m.attitude_wxyz)
                    + [m.attitude_rad.roll, m.attitude_rad.pitch, m.attitude_rad.yaw]
                    + v3(m.body_rates_rad_s) + [float(m.state_seq)])
        if topic == "/reference":
            return [m.t_s] + v3(m.position_m) + v3(m.velocity_m_s)
        if topic == "/error":
            return [m.x, m.y, m.z]
        if topic == "/attitude_setpoint":
            return ([m.thrust_n] + list(m.attitude_wxyz)
                    + [m.attitude_rad.roll, m.attitude_rad.pitch, m.attitude_rad.yaw, float(m.source_seq)])
        if topic == "/motors":
            return list(m.command_rad_s) + list(m.rotor_speed_rad_s)
        if topic == "/wind":
            return v3(m.force_n)
        if topic == "/tf":
            q = m.rotation
            return v3(m.translation) + [q.w, q.x, q.y, q.z]
        if topic == "/reference/pose":
            return v3(m.pose.position)
        return None

    channels = {}
    mismatches = {}
    row_index = {}
    timing_cycles = {}
    with open(run / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            c = channels.setdefault(channel.topic, {
                "schema": schema.name, "encoding": channel.message_encoding,
                "count": 0, "monotonic": True, "last_log_time": None,
                "fields": [fd.name for fd in decoded.DESCRIPTOR.fields],
            })
            if c["last_log_time"] is not None and message.log_time < c["last_log_time"]:
                c["monotonic"] = False
            c["last_log_time"] = message.log_time
            c["count"] += 1
            if between and channel.topic == between[0] and between[1] <= message.log_time <= between[2]:
                in_window += 1
            if channel.topic.startswith("/timing/"):
                timing_cycles.setdefault(channel.topic, set()).add(decoded.cycle)
            k = row_index.get(channel.topic, 0)
            row_index[channel.topic] = k + 1
            want = expected(channel.topic, rows[k]) if k < len(rows) else None
            if want is None:
                continue
            got = actual(channel.topic, decoded)
            bad = [i for i, (a, b) in enumerate(zip(got, want)) if not same(float(a), float(b))]
            if bad:
                mm = mismatches.setdefault(channel.topic, {"rows": 0, "first": None})
                mm["rows"] += 1
                if mm["first"] is None:
                    mm["first"] = {"row": k, "fields": bad, "got": got, "want": want}
    chunks = summary.chunk_indexes if summary else []
    print(json.dumps({
        "rows": len(rows),
        "channels": channels,
        "mismatches": mismatches,
        "metadata": metadata,
        "distinct_timing_cycles": {k: len(v) for k, v in timing_cycles.items()},
        "chunks": len(chunks),
        "compressed_bytes": sum(c.compressed_size for c in chunks),
        "uncompressed_bytes": sum(c.uncompressed_size for c in chunks),
        "compression": sorted({c.compression for c in chunks}),
        "has_summary": summary is not None,
        "between": in_window if between else None,
    }))


if __name__ == "__main__":
    main()
