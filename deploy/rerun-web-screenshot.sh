#!/usr/bin/env bash
# A screenshot of Rerun's web viewer as the station hosts it (`--rerun serve`), during a run of
# the edge on the simulator: what docs/operator.md shows.
#
#   bash deploy/rerun-web-screenshot.sh [OUT.png] [SCENARIO] [SECONDS]
#
# Builds both binaries (dev profile), starts a station (auto-approve, `--rerun serve` on free
# ports) and an edge on loopback, lets the edge run SECONDS (default 40), then points headless
# Chromium (software WebGL through SwiftShader; no GPU needed) at the viewer and saves OUT.png
# (default docs/img/operator-rerun-web.png). Needs `chromium` on PATH.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-docs/img/operator-rerun-web.png}
scenario=${2:-sparse}
seconds=${3:-40}
free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
chromium=$(command -v chromium || command -v chromium-browser || true)
if [ -z "$chromium" ]; then
  echo "rerun-web-screenshot: chromium not found (apt-get install chromium)" >&2
  exit 1
fi
zenoh_port=$(free_port)
grpc_port=$(free_port)
web_port=$(free_port)
endpoint="tcp/127.0.0.1:$zenoh_port"

echo "rerun-web-screenshot: building loggrip-edge and loggrip-operator" >&2
cargo build --quiet -p loggrip-edge -p loggrip-operator --bins
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
bin="$target_dir/debug"
work=$(mktemp -d "${TMPDIR:-/tmp}/loggrip-rerun-web.XXXXXX")
station= edge= browser=
cleanup() {
  for p in $browser $edge $station; do kill "$p" 2>/dev/null || true; done
}
trap cleanup EXIT INT TERM

"$bin/loggrip-operator" run --site demo --machine forwarder-1 --operator demo@station \
  --policy auto-approve --listen "$endpoint" --http off \
  --rerun "serve=$grpc_port,$web_port" >"$work/station.out" 2>"$work/station.log" &
station=$!
sleep 1
RUST_LOG=info,zenoh=warn NO_COLOR=1 "$bin/loggrip-edge" run --site demo --machine forwarder-1 \
  --source "sim:$scenario" --connect "$endpoint" 2>"$work/edge.log" &
edge=$!
sleep "$seconds"
url="http://127.0.0.1:$web_port/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A$grpc_port%2Fproxy&renderer=webgl"
echo "rerun-web-screenshot: opening $url" >&2
# Software WebGL (SwiftShader): the viewer's wasm loads and renders on the CPU; virtual time
# gives it 30 s of page time before the screenshot.
"$chromium" --headless --no-sandbox --disable-quic --no-first-run \
  --disable-background-networking --disable-component-update --disable-sync \
  --use-angle=swiftshader --enable-unsafe-swiftshader --window-size=1600,900 \
  --user-data-dir="$work/profile" --virtual-time-budget=60000 --timeout=90000 \
  --screenshot="$out" "$url" >"$work/chromium.log" 2>&1 &
browser=$!
wait "$browser" || true
browser=
if [ ! -s "$out" ]; then
  echo "rerun-web-screenshot: no screenshot (chromium log: $work/chromium.log)" >&2
  exit 1
fi
echo "rerun-web-screenshot: wrote $out (logs in $work)" >&2
