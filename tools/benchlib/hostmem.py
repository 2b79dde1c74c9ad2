"""Section `hostmem`: how fast a process can first-touch memory that was freed a moment ago, and after
it has stayed free for a few seconds. On a virtual machine whose balloon device reports free pages
to the host, the host takes such pages back, and touching them again is several times slower. That
is what XLA:CPU's per-step temporaries meet when malloc gives them back to the kernel
(borejax/hostmem.py, BENCHMARKS.md).

  python tools/bench.py hostmem                  # 2 GiB, idle gaps 0,0,3,3,0,6 s
  python tools/bench.py hostmem --gaps 0,10
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

DESCRIPTION = "first-touch rate of freshly allocated memory after an idle gap (free page reporting to a VM host)"
COLUMNS = [
    ("idle_s", "idle before allocating, s"),
    ("gib", "GiB touched"),
    ("gb_per_s", "first-touch GB/s"),
    ("faults", "page faults"),
]
REPORTING_ORDER = "/sys/module/page_reporting/parameters/page_reporting_order"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gib", type=float, default=2.0, help="size of each allocation in GiB (default: 2)")
    parser.add_argument("--gaps", default="0,0,3,3,0,6",
                        help="comma-separated idle seconds before each allocation (default: 0,0,3,3,0,6)")


def _balloon() -> str:
    drivers = []
    for dev in sorted(os.listdir("/sys/bus/virtio/devices")) if os.path.isdir("/sys/bus/virtio/devices") else []:
        driver = os.path.realpath(f"/sys/bus/virtio/devices/{dev}/driver")
        if driver.endswith("virtio_balloon"):
            with open(f"/sys/bus/virtio/devices/{dev}/features") as f:
                bits = f.read().strip()
            # VIRTIO_BALLOON_F_REPORTING is feature bit 5 (the file lists bit 0 first)
            drivers.append("free page reporting " + ("on" if len(bits) > 5 and bits[5] == "1" else "off"))
    if not drivers:
        return "no virtio balloon"
    order = ""
    if os.path.exists(REPORTING_ORDER):
        with open(REPORTING_ORDER) as f:
            order = f" (page_reporting_order {f.read().strip()})"
    return "virtio balloon, " + ", ".join(drivers) + order


def run(args) -> dict:
    gaps = [0.0, 0.0, 3.0] if args.quick else [float(g) for g in args.gaps.split(",")]
    gib = min(args.gib, 0.25) if args.quick else args.gib
    n = int(gib * 2**30)
    rows = []
    for gap in gaps:
        time.sleep(gap)
        f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
        block = np.empty(n, np.uint8)  # a fresh mapping: nothing is touched until the fill
        block.fill(1)
        dt = time.perf_counter() - t0
        rows.append({"idle_s": gap, "gib": gib, "gb_per_s": round(n / dt / 1e9, 2),
                     "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0})
        del block  # freed at once: numpy hands a block this large back to the kernel
    return {"rows": rows, "columns": COLUMNS,
            "notes": [f"this machine: {_balloon()}",
                      "The first row also pays for pages the process never had; later rows reuse memory "
                      "that was freed the moment before, unless the idle gap let the host take it back."]}
