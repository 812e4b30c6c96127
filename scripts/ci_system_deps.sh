#!/usr/bin/env bash
# System packages and the npm package the I/O tests need (tests/io/test_browser.py,
# tests/io/test_window.py, bench/bench_io.py):
#   - Debian's chromium (headless browser for the http sink's page), xvfb (a real X server for the
#     window sink) and imagemagick (`import`, for screenshots of it);
#   - playwright-core, pinned in tools/browser/package-lock.json, which drives that chromium
#     (it never downloads a browser of its own).
# Idempotent: packages already there are not fetched again.  Needs root (CI runs as root).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

need=()
command -v chromium >/dev/null 2>&1 || need+=(chromium)
command -v Xvfb >/dev/null 2>&1 || need+=(xvfb)
command -v import >/dev/null 2>&1 && import -version 2>/dev/null | grep -q ImageMagick || need+=(imagemagick)
command -v node >/dev/null 2>&1 || need+=(nodejs)
command -v npm >/dev/null 2>&1 || need+=(npm)
if ((${#need[@]})); then
  echo "ci_system_deps: apt-get install ${need[*]}" >&2
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

cd "$here/tools/browser"
locked="$(node -p 'require("./package-lock.json").packages["node_modules/playwright-core"].version')"
installed="$(node -p 'try { require("./node_modules/playwright-core/package.json").version } catch { "" }')"
if [[ "$locked" != "$installed" ]]; then
  echo "ci_system_deps: npm ci in tools/browser" >&2
  npm ci --no-audit --no-fund --loglevel=error
fi
echo "ci_system_deps: chromium $(chromium --version 2>/dev/null | awk '{print $2}'), playwright-core $(node -p 'require("./node_modules/playwright-core/package.json").version')" >&2
