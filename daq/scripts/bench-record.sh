#!/usr/bin/env bash
# daq's own CPU (utime+stime from /proc) and RSS while it records, with the simulator
# in a separate process (so its CPU is not counted), plus what the recorder saw: drops
# and F/T arrival jitter p50/p99/max (|interval - 1/rate|, from the driver's arrival
# stamps).
#
# Usage: daq/scripts/bench-record.sh [seconds] [rate[@WxH]...]
#   e.g. daq/scripts/bench-record.sh 20 800@640x480 7000@1920x1080
#   (rate: RDT Hz; WxH: the simulated stereo camera, 30 fps MJPEG; "none" for no camera)
# Needs release builds of daq and sim:
#   cargo build --release -p daq -p sim   (CARGO_TARGET_DIR is honoured)
set -euo pipefail
DUR=${1:-20}; shift || true
RATES=${*:-800 7000}
T=${CARGO_TARGET_DIR:-target}/release
DAQ=${DAQ_BIN:-$T/daq}
SIM=${SIM_BIN:-$T/sim}
HZ=$(getconf CLK_TCK)
WORK=$(mktemp -d /tmp/daq-bench.XXXXXX)
trap 'rm -rf "$WORK"' EXIT

free_port() { python3 -c 'import socket; s=socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

for SPEC in $RATES; do
  RATE=${SPEC%@*}; RES=640x480
  [[ $SPEC == *@* ]] && RES=${SPEC#*@}
  if [[ $RES == none ]]; then CAM=false; W=640; H=480; else CAM=true; W=${RES%x*}; H=${RES#*x}; fi
  P1=$(free_port); P2=$(free_port)
  cat > "$WORK/scenario.toml" <<EOF
[ati]
rdt_addr = "127.0.0.1:0"
http_addr = "127.0.0.1:0"
rate_hz = $RATE
[camera]
enabled = $CAM
addr = "127.0.0.1:0"
width = $W
height = $H
[control]
addr = "127.0.0.1:0"
[dvrk]
[[dvrk.streamers]]
name = "streamerPSM1"
arm = "PSM1"
fault_key = "psm1"
dest = "127.0.0.1:$P1"
bind = "127.0.0.1:0"
[[dvrk.streamers]]
name = "streamerPSM2"
arm = "PSM2"
fault_key = "psm2"
dest = "127.0.0.1:$P2"
bind = "127.0.0.1:0"
EOF
  "$SIM" run --scenario "$WORK/scenario.toml" --duration $((DUR + 15)) > "$WORK/ports.json" 2>"$WORK/sim.log" &
  SIMPID=$!
  for _ in $(seq 50); do python3 -c "import json,sys; json.load(open('$WORK/ports.json'))" 2>/dev/null && break; sleep 0.1; done
  read -r RDT HTTP CAMADDR < <(python3 -c "import json; p=json.load(open('$WORK/ports.json')); print(p['ati_rdt'], p['ati_http'], p.get('camera') or '-')")
  cat > "$WORK/rig.toml" <<EOF
name = "bench"
[ati]
sensor = "$RDT"
local = "127.0.0.1:0"
http = "$HTTP"
rate_hz = $RATE
[[psm]]
arm = "PSM1"
local = "127.0.0.1:$P1"
streamer_ip = "127.0.0.1"
[[psm]]
arm = "PSM2"
local = "127.0.0.1:$P2"
streamer_ip = "127.0.0.1"
EOF
  if [[ $CAM == true ]]; then
    printf '[camera]\nleft = "http://%s/left"\nright = "http://%s/right"\nmax_frame_kib = 2048\n' "$CAMADDR" "$CAMADDR" >> "$WORK/rig.toml"
  fi
  RUST_LOG=warn "$DAQ" record --rig "$WORK/rig.toml" --out "$WORK/rec" --session "bench$RATE-$RES-$$" \
    --episodes 1 --duration "$DUR" --no-tui < /dev/null > "$WORK/summary.json" 2>"$WORK/daq.log" &
  PID=$!
  sleep 3   # warm-up: drivers started, episode running
  read -r u0 s0 < <(awk '{print $14, $15}' /proc/$PID/stat)
  t0=$(date +%s.%N)
  sleep $((DUR - 4))
  read -r u1 s1 < <(awk '{print $14, $15}' /proc/$PID/stat)
  t1=$(date +%s.%N)
  RSS=$(awk '/VmRSS/ {print $2}' /proc/$PID/status)
  HWM=$(awk '/VmHWM/ {print $2}' /proc/$PID/status)
  wait $PID || { echo "daq failed:"; tail -5 "$WORK/daq.log"; }
  kill $SIMPID 2>/dev/null || true
  wait $SIMPID 2>/dev/null || true
  python3 - "$WORK/summary.json" <<EOF
import json, sys
u = ($u1 - $u0) / $HZ; s = ($s1 - $s0) / $HZ; w = $t1 - $t0
lines = [json.loads(l) for l in open(sys.argv[1]) if l.startswith('{')]
e = lines[-1] if lines else {}
j = e.get('jitter_us', {}).get('/ati/wrench', [float('nan')] * 3)
m = e.get('messages', {})
d = e.get('dropped', {})
dur = e.get('duration_s', float('nan'))
cam = "$CAM" == "true"
fps = " + 2 x %.1f/%.1f fps $RES JPEG" % (m.get('/camera/left/image/compressed', 0) / dur, m.get('/camera/right/image/compressed', 0) / dur) if cam else ""
print(f"wrench {$RATE} Hz + 2 x 100 Hz joints{fps}: daq cpu {(u+s)/w*100:.1f}% of one core "
      f"(user {u:.2f}s sys {s:.2f}s over {w:.1f}s), RSS {$RSS/1024:.1f} MiB (peak {$HWM/1024:.1f} MiB)")
print(f"  episode {dur:.2f} s: /ati/wrench {m.get('/ati/wrench')} msgs "
      f"({m.get('/ati/wrench', 0)/dur:.1f} Hz), recorder dropped {sum(d.values())}, "
      f"device lost {e.get('device_lost', {}).get('/ati/wrench')}, "
      f"F/T arrival jitter p50 {j[0]:.0f} us, p99 {j[1]:.0f} us, max {j[2]:.0f} us")
EOF
done
