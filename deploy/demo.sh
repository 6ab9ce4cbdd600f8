#!/usr/bin/env bash
# The main job, on one machine: an operator station and an edge as two processes talking over
# Zenoh on loopback; the station approves every graspable proposal and the simulated crane
# loads the scenario's logs.
#
#   bash deploy/demo.sh [SCENARIO] [PORT]
#
# SCENARIO: sparse (default; 5 logs), dense (10), unorganized (16), or a scenario file
# (sim:FILE.toml). PORT: the station's tcp port on 127.0.0.1 (default: a free one).
#
# Builds both binaries (release; the first build takes several minutes), starts
# `loggrip-operator run --policy auto-approve` listening on tcp/127.0.0.1:PORT, and starts
# `loggrip-edge run --until-cleared` connected to it. The edge stops when every log is loaded
# (or when the drive is over); the station then prints its summary: logs loaded, grips failed,
# commands rejected, capture-to-station latency of candidates (median / p99). The station also
# writes a Rerun recording of the run to recordings/ (open it with `rerun recordings/FILE.rrd`).
# Exit status 0 only if every log was loaded. Multicast scouting is off; nothing leaves loopback.
set -euo pipefail
cd "$(dirname "$0")/.."
scenario=${1:-sparse}
case "$scenario" in
  sim:*) source_spec=$scenario ;;
  *) source_spec="sim:$scenario" ;;
esac
port=${2:-$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
endpoint="tcp/127.0.0.1:$port"
machine=forwarder-1

echo "demo: building loggrip-edge and loggrip-operator (release)" >&2
cargo build --release --quiet -p loggrip-edge -p loggrip-operator --bins
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
bin="$target_dir/release"
logs=$(mktemp -d "${TMPDIR:-/tmp}/loggrip-demo.XXXXXX")

echo "demo: station listens on $endpoint; edge runs $source_spec (logs in $logs)" >&2
"$bin/loggrip-operator" run --site demo --machine "$machine" --operator demo@station \
  --policy auto-approve --listen "$endpoint" --recordings recordings \
  >"$logs/station.out" 2>"$logs/station.log" &
station=$!
edge=
cleanup() {
  [ -n "$edge" ] && kill "$edge" 2>/dev/null || true
  kill "$station" 2>/dev/null || true
}
trap cleanup EXIT INT TERM
sleep 1

# Grip events as they happen, from the edge's log.
RUST_LOG=info,zenoh=warn NO_COLOR=1 "$bin/loggrip-edge" run --site demo --machine "$machine" \
  --source "$source_spec" --until-cleared --connect "$endpoint" 2>"$logs/edge.log" &
edge=$!
tail -n +1 -f "$logs/edge.log" --pid "$edge" 2>/dev/null \
  | grep --line-buffered -E "GripDone|GripFailed|every log|ERROR|Error" \
  | sed -u -E 's/^[^ ]+ +[A-Z]+ +[a-z_:]+: //' >&2 &
edge_status=0
wait "$edge" || edge_status=$?
edge=
station_status=0
wait "$station" || station_status=$?
echo "demo: summary" >&2
cat "$logs/station.out"
if [ "$edge_status" -ne 0 ]; then
  echo "demo: the edge ended with status $edge_status (log: $logs/edge.log)" >&2
  tail -n 3 "$logs/edge.log" >&2
  exit 1
fi
if [ "$station_status" -ne 0 ]; then
  echo "demo: the station ended with status $station_status (log: $logs/station.log)" >&2
  exit 1
fi
grep -h "recording written" "$logs/station.log" | sed -E 's/.*recording written: /demo: rerun recording: /' >&2 || true
echo "demo: every log of $source_spec loaded" >&2
