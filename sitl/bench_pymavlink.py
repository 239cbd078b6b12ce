#!/usr/bin/env python3
"""Times pymavlink's parse-only loop over a .tlog, the baseline vrwcal's reader is compared with.

    python3 sitl/bench_pymavlink.py FILE.tlog [--dialect ardupilotmega]

Prints JSON {messages, seconds, messages_per_s, ...}: `mavutil.mavlink_connection(file)` then
`recv_msg()` until it returns None (no decoding into SI units, no other work).
"""

import argparse
import json
import os
import sys
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("tlog")
    p.add_argument("--dialect", default="ardupilotmega")
    p.add_argument("--mavlink2", action="store_true",
                   help="set MAVLINK20=1 before importing pymavlink (needed to parse MAVLink 2 "
                        "extension fields; framing of both versions works either way)")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    if a.mavlink2:
        os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    started = time.perf_counter()
    conn = mavutil.mavlink_connection(a.tlog, dialect=a.dialect)
    n = 0
    while conn.recv_msg() is not None:
        n += 1
    seconds = time.perf_counter() - started
    import pymavlink
    print(json.dumps({
        "file": a.tlog,
        "bytes": os.path.getsize(a.tlog),
        "messages": n,
        "seconds": seconds,
        "messages_per_s": n / seconds if seconds > 0 else None,
        "pymavlink": getattr(pymavlink, "__version__", "unknown"),
        "python": sys.version.split()[0],
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
