#!/bin/sh
# A simulated lot, its HTML report, and a screenshot of that report in headless Chromium (Debian's chromium):
#   sh scripts/report-screenshot.sh [OUT.png]      (default docs/report-screenshot.png)
# Everything else goes to a temporary directory that is removed at the end.
set -eu
cd "$(dirname "$0")/.."
OUT=${1:-docs/report-screenshot.png}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
.venv/bin/cell run --sim --parts 40 --lot LOT-DEMO --db "$TMP/cell.db" --log "$TMP/lot.jsonl" --quiet >/dev/null
.venv/bin/cell report --db "$TMP/cell.db" --ideal-cycle-s 0.3 --html "$TMP/report.html" >/dev/null
chromium --headless --no-sandbox --disable-gpu --disable-background-networking --disable-component-update \
    --disable-sync --no-first-run --user-data-dir="$TMP/chromium" --hide-scrollbars --window-size=1150,2900 \
    --screenshot="$TMP/shot.png" "file://$TMP/report.html" 2>/dev/null
mkdir -p "$(dirname "$OUT")"
cp "$TMP/shot.png" "$OUT"
echo "report-screenshot: $OUT"
