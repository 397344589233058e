#!/usr/bin/env python3
"""An example guidance loop on agriloc's pose: wait for each pose, steer on valid ones.

    python3 python/examples/guidance_loop.py --ns agriloc --count 500

Prints one line per second, and with --json a summary on the last line (the CI test reads it).
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agriloc_client import PoseClient  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", default=None, help="pipeline namespace (default $AGRILOC_NS or agriloc)")
    ap.add_argument("--agriloc", default=None, help="the agriloc binary (for the type layout)")
    ap.add_argument("--count", type=int, default=0, help="stop after this many valid poses")
    ap.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    client = PoseClient(ns=a.ns, agriloc=a.agriloc)
    t_end = time.monotonic() + a.timeout
    valid = invalid = timeouts = 0
    seqs = []
    max_age_s = 0.0
    last_print = time.monotonic()
    lat = []
    while time.monotonic() < t_end and (a.count == 0 or valid < a.count):
        pose = client.wait_pose(timeout_s=0.1)
        if pose is None:
            timeouts += 1
            continue
        seqs.append(int(pose.header.seq))
        lat.append(pose.since_publish_s)
        if not pose.valid:
            invalid += 1  # fusion cannot vouch for it: a controller must not steer on it
            continue
        valid += 1
        max_age_s = max(max_age_s, pose.age_s)
        # "Steering": the heading to hold and the pose's own uncertainty.
        sigma = math.sqrt(max(pose.cov[0], pose.cov[6], 0.0))
        if time.monotonic() - last_print >= 1.0:
            last_print = time.monotonic()
            print(
                f"seq {pose.header.seq} x {pose.x_m:8.3f} y {pose.y_m:8.3f} "
                f"heading {math.degrees(pose.heading_rad):7.2f} deg sigma {sigma * 100:.1f} cm "
                f"PL {pose.hpl_m * 100:.1f} cm age {pose.age_s * 1e3:.2f} ms",
                file=sys.stderr,
            )
    increasing = all(b > a_ for a_, b in zip(seqs, seqs[1:]))
    lat.sort()
    summary = {
        "valid": valid,
        "invalid": invalid,
        "timeouts": timeouts,
        "received": client.received,
        "seq_first": seqs[0] if seqs else None,
        "seq_last": seqs[-1] if seqs else None,
        "seq_increasing": increasing,
        "max_age_s": max_age_s,
        "publish_to_python_p50_us": lat[len(lat) // 2] * 1e6 if lat else None,
        "type_name": client.types.TYPE_NAME,
        "size": __import__("ctypes").sizeof(client.types.PAYLOAD),
        "stale_1s": client.is_stale(1.0),
    }
    client.close()
    if a.json:
        print(json.dumps(summary))
    return 0 if valid > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
