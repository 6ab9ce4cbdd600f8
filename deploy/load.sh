#!/usr/bin/env bash
# The long load run (docs/load.md): one operator station (`loggrip-operator run --policy
# manual`) and 50 simulated machines at 15 Hz (`loggrip-loadgen`) through a site router, all on
# loopback, for 10 minutes.
#
#   bash deploy/load.sh [SECONDS]
#
# SECONDS: the length of the load (default 600). It runs the test tests/tests/load.rs (CI runs
# the same test for 25 s) in the dev profile, the build CI makes (opt-level 1; docs/load.md's
# figures come from it); LOGGRIP_LOAD_RELEASE=1 builds and runs release instead. The test
# prints the figures (`load: ...` lines) and fails when a candidate message is lost, when the
# station refuses a sample, when its peak resident memory exceeds LOGGRIP_LOAD_MAX_RSS_MIB
# (256), or (runs of 300 s and longer) when its memory grows by 1 MiB/min or more over the
# second half. The other knobs of the test pass through: LOGGRIP_LOAD_MACHINES,
# LOGGRIP_LOAD_HZ, LOGGRIP_LOAD_VIEWS=1 (camera frames and clouds too), LOGGRIP_LOAD_RECORD=1
# (Rerun recordings of every machine), LOGGRIP_LOAD_ROUTER=zenoh-default.
# Multicast scouting is off; nothing leaves loopback.
set -euo pipefail
cd "$(dirname "$0")/.."
export LOGGRIP_LOAD_S="${1:-${LOGGRIP_LOAD_S:-600}}"
profile=()
if [[ "${LOGGRIP_LOAD_RELEASE:-}" == 1 ]]; then profile=(--release); fi
echo "load: ${LOGGRIP_LOAD_S} s; building ${profile[*]:-(dev profile)} and running tests/tests/load.rs" >&2
exec cargo test "${profile[@]}" -p loggrip-tests --test load -- --nocapture
