"""Reads what a cut-short run.mcap holds (a full disk, a killed supervisor) with the reference
MCAP reader's stream reader, record by record from the start; prints one JSON object.

usage: mcap_prefix.py <run.mcap>

Output: messages (read before the first record that does not parse), last_log_time_ns (the
newest of them), topics (message count per topic), topic_last_ns (the newest log time per
topic) and error (what ended the reading, null when the file ends as an MCAP should).
"""

import json
import sys

from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader


def main():
    topics, channels, last_ns = {}, {}, {}
    out = {"messages": 0, "last_log_time_ns": None, "topics": topics, "topic_last_ns": last_ns,
           "error": None}
    with open(sys.argv[1], "rb") as f:
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Message):
                    out["messages"] += 1
                    last = out["last_log_time_ns"]
                    out["last_log_time_ns"] = r.log_time if last is None else max(last, r.log_time)
                    topic = channels.get(r.channel_id, "?")
                    topics[topic] = topics.get(topic, 0) + 1
                    last_ns[topic] = max(last_ns.get(topic, r.log_time), r.log_time)
        except Exception as e:  # noqa: BLE001 - what ended the reading is the output
            out["error"] = "%s: %s" % (type(e).__name__, e)
    print(json.dumps(out))


main()
