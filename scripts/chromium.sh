#!/usr/bin/env bash
# Make sure Debian's chromium is at /usr/bin/chromium for the dashboard's browser test
# (tests/service/test_service_dashboard.py drives it with Playwright; Playwright's own browser
# download is never used). Installs the package with apt-get when it is missing.
set -euo pipefail
if [ -x /usr/bin/chromium ]; then
  echo "chromium.sh: $(/usr/bin/chromium --version 2>/dev/null | head -n 1)"
  exit 0
fi
echo "chromium.sh: installing chromium (apt-get)"
export DEBIAN_FRONTEND=noninteractive
apt-get update -q >/dev/null
apt-get install -y -q chromium >/dev/null
echo "chromium.sh: $(/usr/bin/chromium --version 2>/dev/null | head -n 1)"
