#!/bin/sh
# What the test suite needs from the system, beside Python 3 and gcc: Debian's headless Chromium and its driver
# (tests/test_reports_browser.py drives the reports in a real browser). Installs them only where they are missing,
# as root or through sudo. Run by the README's test command and by .ci/run.
set -eu
if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "tools/system-deps.sh: the browser tests need chromium and chromedriver at /usr/bin; this is not a" \
       "Debian-like system (no apt-get): install them with your package manager" >&2
  exit 1
fi
as_root=""
if [ "$(id -u)" -ne 0 ]; then
  as_root="sudo"
fi
echo "tools/system-deps.sh: installing Debian's chromium and chromium-driver for the browser tests" >&2
export DEBIAN_FRONTEND=noninteractive
$as_root apt-get update -qq
$as_root apt-get install -y -qq chromium chromium-driver >/dev/null
