#!/usr/bin/env bash
# Debian's chromium for the viewer's browser tests (tests/test_viewer.py drive it with Playwright through
# executable_path=/usr/bin/chromium). Never downloads a browser build: the distribution package only.
set -euo pipefail
if [ -x /usr/bin/chromium ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
  SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update
$SUDO apt-get install -y --no-install-recommends chromium
/usr/bin/chromium --version
