#!/usr/bin/env bash
# Take a screenshot of Rerun's web viewer showing a saved run (what docs/view/live_view.png is):
#   ./scripts/screenshot-view.sh RUN.rrd OUT.png [SECONDS]
# Headless Chromium (Debian's, software WebGL) driven by Playwright in a venv of its own; the viewer is the
# one rerun-sdk ships (`rerun --serve-web`). Not part of the tests: a documentation step.
set -euo pipefail
cd "$(dirname "$0")/.."
rrd=$1 out=$2 wait=${3:-45}
command -v chromium >/dev/null || DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
[ -x .venv-shot/bin/python ] || { python3 -m venv .venv-shot && .venv-shot/bin/pip install -q playwright; }
.venv/bin/rerun --serve-web "$rrd" --web-viewer-port 9090 >/dev/null 2>&1 &
server=$!
trap 'kill $server' EXIT
sleep 3
.venv-shot/bin/python - "$out" "$wait" <<'PY'
import sys, time
from playwright.sync_api import sync_playwright

out, wait = sys.argv[1], float(sys.argv[2])
url = "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy&renderer=webgl"
flags = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
with sync_playwright() as p:
    browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=flags)
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    page.goto(url)
    time.sleep(wait)  # the wasm viewer loads and draws on a software rasteriser: no page event says "drawn"
    page.screenshot(path=out)
    browser.close()
PY
echo "screenshot: $out"
