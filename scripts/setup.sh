#!/usr/bin/env bash
# Create .venv and install the project with its test tools. torch is pinned to the CPU
# build 2.13.0 (a plain `torch` would pull a multi-GB CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".[test]"
# the browser of tests/test_dashboard.py, Debian's chromium (Playwright drives it; nothing is
# downloaded by Playwright itself): where apt-get cannot install it, that test skips, saying so
if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null; then
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >/dev/null 2>&1 \
        || echo "setup: could not install chromium; tests/test_dashboard.py will be skipped" >&2
fi
