"""Independent codec check: re-encode the bridge's messages with pymavlink and compare bytes.

Reads a JSON list of {name, fields, sysid, compid, seq, hex, sign?} from argv[1]; for each entry
builds the same message with pymavlink (MAVLink 2, common dialect), packs it with the same
header (signed with pymavlink's signing when `sign` = {key, link_id, timestamp} is given), and
also decodes the bridge's bytes (verifying their signature when signed). Writes a JSON list of {name, hex, decoded_ok,
fields_ok} to stdout.
"""
import json
import math
import os
import sys

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402


def same(a, b):
    if a is None or b is None:
        return a is b
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-6 * max(1.0, abs(a))
    return a == b


def main():
    spec = json.load(open(sys.argv[1]))
    out = []
    for m in spec:
        mav = mavlink2.MAVLink(None, srcSystem=m["sysid"], srcComponent=m["compid"])
        mav.seq = m["seq"]
        rx = mavlink2.MAVLink(None)
        sign = m.get("sign")
        if sign is not None:
            # pymavlink's own signing: it signs what it packs and verifies what it decodes
            for side in (mav, rx):
                side.signing.secret_key = bytes.fromhex(sign["key"])
                side.signing.link_id = sign["link_id"]
                side.signing.timestamp = sign["timestamp"]
            mav.signing.sign_outgoing = True
        cls = getattr(mavlink2, "MAVLink_%s_message" % m["name"].lower())
        msg = cls(**m["fields"])
        packed = bytes(msg.pack(mav))
        rust = bytes.fromhex(m["hex"])
        decoded = rx.decode(bytearray(rust))
        wrong = [k for k, v in m["fields"].items() if not same(getattr(decoded, k, None), v)]
        fields_ok = decoded.get_type() == m["name"] and not wrong
        out.append({"name": m["name"], "hex": packed.hex(), "fields_ok": fields_ok, "wrong": wrong})
    json.dump(out, sys.stdout)


main()
