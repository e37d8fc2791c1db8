#!/usr/bin/env bash
# CPU of the whole simulator at real rates (release build), all clients connected.
# Usage: sim/scripts/cpu.sh [seconds] [extra sim args...]
set -euo pipefail
DUR=${1:-20}; shift || true
BIN=${SIM_BIN:-${CARGO_TARGET_DIR:-target}/release/sim}
"$BIN" run --duration $((DUR + 6)) "$@" >/dev/null 2>/tmp/sim_cpu.log &
PID=$!
sleep 2
python3 "$(dirname "$0")/cpu_load.py" "$DUR" &
LOAD=$!
sleep 2   # let clients connect
HZ=$(getconf CLK_TCK)
read -r u0 s0 < <(awk '{print $14, $15}' /proc/$PID/stat)
t0=$(date +%s.%N)
sleep $((DUR - 4))
read -r u1 s1 < <(awk '{print $14, $15}' /proc/$PID/stat)
t1=$(date +%s.%N)
wait $LOAD
kill $PID 2>/dev/null || true
wait $PID 2>/dev/null || true
python3 -c "
u=($u1-$u0)/$HZ; s=($s1-$s0)/$HZ; w=$t1-$t0
print(f'sim cpu: user {u:.2f}s sys {s:.2f}s over {w:.1f}s wall = {(u+s)/w*100:.1f}% of one core')"
