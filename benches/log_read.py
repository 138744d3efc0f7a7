"""Reads every message of an MCAP file with the official Python `mcap` reader (no decoding), for
comparison with vpd's reader (crates/vpd-log/examples/read_all.rs). Prints JSON."""
import json
import sys
import time

from mcap.reader import make_reader

t0 = time.perf_counter()
n = 0
nbytes = 0
with open(sys.argv[1], "rb") as f:
    for _schema, _channel, message in make_reader(f).iter_messages():
        n += 1
        nbytes += len(message.data)
s = time.perf_counter() - t0
print(json.dumps({"reader": "python-mcap", "messages": n, "bytes": nbytes, "seconds": round(s, 6), "messages_per_s": round(n / s)}))
