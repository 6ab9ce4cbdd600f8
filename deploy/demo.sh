#!/usr/bin/env bash
# The quick-start demo: an edge and an operator on this machine, talking over Zenoh on loopback.
#   bash deploy/demo.sh [SECONDS] [PORT]
# Builds both binaries (release), starts `loggrip-operator watch` listening on 127.0.0.1:PORT,
# starts `loggrip-edge run` connecting to it, prints what the operator receives, and stops both
# after SECONDS (default 10). Multicast scouting is off; nothing leaves loopback.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-10}
port=${2:-7447}
endpoint="tcp/127.0.0.1:$port"

echo "demo: building loggrip-edge and loggrip-operator (release; the first build takes several minutes)"
cargo build --release --quiet -p loggrip-edge -p loggrip-operator --bins
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
bin="$target_dir/release"

echo "demo: operator listens on $endpoint, edge connects; ${seconds} s"
"$bin/loggrip-operator" watch --site demo --listen "$endpoint" --duration-s "$seconds" &
watcher=$!
trap 'kill $watcher 2>/dev/null || true' EXIT
sleep 1
"$bin/loggrip-edge" run --site demo --machine forwarder-1 --source sim:sparse \
  --connect "$endpoint" --frames $(( (seconds - 2) * 13 ))
wait $watcher
echo "demo: done"
