#!/usr/bin/env python3
"""Times pymavlink's DFReader reading a DataFlash log end to end (every record parsed, the
baseline for vrwcal's replay speed). Prints JSON: file, records, seconds, records per second.
Usage: bench_dfreader.py LOG.bin
"""

import json
import sys
import time

from pymavlink import DFReader


def main():
    path = sys.argv[1]
    t0 = time.perf_counter()
    r = DFReader.DFReader_binary(path, zero_time_base=False)
    n = 0
    while r.recv_msg() is not None:
        n += 1
    dt = time.perf_counter() - t0
    print(json.dumps({"file": path, "records": n, "seconds": dt, "records_per_s": n / dt}))


if __name__ == "__main__":
    main()
