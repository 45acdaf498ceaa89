#!/usr/bin/env bash
# Install Debian's chromium for the pilot console's browser test (tests/test_console.py), only if it is absent.
# Playwright drives this system browser; nothing downloads a browser of its own. Idempotent and quiet.
# A failure to install is reported and ignored: the browser test then skips with one line.
set -uo pipefail

if [ -x /usr/bin/chromium ]; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "ci_chromium: no apt-get here; the console's browser test will skip" >&2
  exit 0
fi
SUDO=""
if [ "$(id -u)" != 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; else
    echo "ci_chromium: not root and no sudo; the console's browser test will skip" >&2
    exit 0
  fi
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq >/dev/null 2>&1 || echo "ci_chromium: apt-get update failed; trying the install anyway" >&2
if ! $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1; then
  echo "ci_chromium: apt-get install chromium failed; the console's browser test will skip" >&2
fi
[ -x /usr/bin/chromium ] && echo "ci_chromium: $(/usr/bin/chromium --version 2>/dev/null | head -n 1)"
exit 0
