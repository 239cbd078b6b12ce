#!/usr/bin/env python3
"""What pymavlink's DFReader reads from DataFlash logs, as JSON, for vrwcal's parity test.

For each file: the record count per message type, and per type and numeric field the sum, the
first and the last value (as DFReader scales them: c/C/e/E x0.01, L x1e-7); per string field the
first value. FMT records are counted like any other. Usage: df_parity.py LOG.bin [LOG.bin ...]
"""

import json
import sys

from pymavlink import DFReader


def summarise(path):
    r = DFReader.DFReader_binary(path, zero_time_base=False)
    counts, fields = {}, {}
    while True:
        m = r.recv_msg()
        if m is None:
            break
        t = m.get_type()
        counts[t] = counts.get(t, 0) + 1
        per = fields.setdefault(t, {})
        for name in m.get_fieldnames():
            v = getattr(m, name)
            if isinstance(v, bool):
                v = int(v)
            if isinstance(v, (int, float)):
                s = per.setdefault(name, {"sum": 0.0, "first": v, "last": v})
                s["sum"] += float(v)
                s["last"] = v
            elif isinstance(v, (str, bytes)) and name not in per:
                per[name] = {"first_str": v if isinstance(v, str) else v.decode("utf-8", "replace")}
    return {"file": path, "counts": counts, "fields": fields}


def main():
    print(json.dumps([summarise(p) for p in sys.argv[1:]], sort_keys=True))


if __name__ == "__main__":
    main()
