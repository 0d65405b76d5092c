"""Independent ROS 2 decoder for fieldcal's interop tests.

Decodes every message of an MCAP file with the `mcap-ros2-support` package (not fieldcal
code) and prints one JSON document: {"topics": {topic: {"type": ..., "count": n}},
"messages": [{"topic": ..., "log_time": ..., "value": {...}}]}. Floats that are NaN or
infinite become null, bytes become lists of integers, as serde_json writes them.
"""
import json
import math
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def plain(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, (int, str, bool)) or v is None:
        return v
    slots = getattr(v, "__slots__", None)
    if slots is not None:
        return {k: plain(getattr(v, k)) for k in slots}
    return {k: plain(x) for k, x in vars(v).items()}


def main(path, topics_only):
    out = {"topics": {}, "messages": []}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            t = out["topics"].setdefault(channel.topic, {"type": schema.name, "count": 0})
            t["count"] += 1
            if not topics_only:
                out["messages"].append({"topic": channel.topic, "log_time": message.log_time, "value": plain(decoded)})
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1], "--counts" in sys.argv[2:])
