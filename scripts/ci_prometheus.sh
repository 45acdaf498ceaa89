#!/usr/bin/env bash
# Install Debian's prometheus (the server and promtool) for tests/test_deploy_*.py, only if it is absent: promtool
# checks the configs and runs the alert rules' unit tests (deploy/prometheus/tests/, tests/test_deploy_monitoring.py),
# the server scrapes the live test's cluster (tests/test_deploy_live.py).
# Idempotent and quiet; never starts the packaged service (the tests start their own on 127.0.0.1).
# A failure to install is reported and ignored: the Prometheus tests then skip with a reason.
set -uo pipefail

if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "ci_prometheus: no apt-get here; the Prometheus tests will skip" >&2
  exit 0
fi
SUDO=""
if [ "$(id -u)" != 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; else
    echo "ci_prometheus: not root and no sudo; the Prometheus tests will skip" >&2
    exit 0
  fi
fi
# policy-rc.d 101: the package's maintainer scripts must not start a prometheus service
policy=/usr/sbin/policy-rc.d
made_policy=0
if [ ! -e "$policy" ]; then
  printf '#!/bin/sh\nexit 101\n' | $SUDO tee "$policy" >/dev/null && $SUDO chmod 0755 "$policy" && made_policy=1
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq >/dev/null 2>&1 || echo "ci_prometheus: apt-get update failed; trying the install anyway" >&2
if ! $SUDO apt-get install -y -qq --no-install-recommends prometheus >/dev/null 2>&1; then
  echo "ci_prometheus: apt-get install prometheus failed; the Prometheus tests will skip" >&2
fi
if [ "$made_policy" = 1 ]; then
  $SUDO rm -f "$policy"
fi
command -v prometheus >/dev/null 2>&1 && echo "ci_prometheus: $(prometheus --version 2>&1 | head -n 1)"
exit 0
