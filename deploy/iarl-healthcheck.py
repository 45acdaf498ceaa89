#!/usr/bin/env python3
"""The iarl image's HEALTHCHECK: healthy when every iarl process of this container that serves Prometheus metrics
(`--metrics-port N`, N > 0) answers GET /metrics on 127.0.0.1:N within 3 s, and there is at least one.

It reads the ports from the processes' own command lines (/proc/*/cmdline), so it needs no configuration: the
learner, the evaluator, the router and an actor pair (whose ports iarl-actor-pair may have moved to a slot)
alike. `iarl-healthcheck PORT...` checks those ports instead. Exit 0 healthy, 1 not."""

import sys
import urllib.request
from pathlib import Path


def metrics_ports() -> set[int]:
    ports = set()
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmdline.read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if not any(a == "iarl" or a.endswith("/iarl") or a == "iarl.cli" for a in argv[:3]):
            continue
        for flag, value in zip(argv, argv[1:], strict=False):
            if flag == "--metrics-port" and value.isdigit() and int(value) > 0:
                ports.add(int(value))
    return ports


def main() -> int:
    ports = {int(a) for a in sys.argv[1:]} or metrics_ports()
    if not ports:
        print("iarl-healthcheck: no iarl process serves --metrics-port here")
        return 1
    for port in sorted(ports):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=3) as r:
                r.read(1)
        except OSError as e:
            print(f"iarl-healthcheck: /metrics on port {port}: {e}")
            return 1
    print("iarl-healthcheck: ok " + " ".join(map(str, sorted(ports))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
