#!/usr/bin/env bash
# The SocketCAN demo: candump, the plant side and a controller per robot on vcan0, then a decoded summary.
#
#   examples/vcan/run.sh [INTERFACE]          # on a Linux host with vcan0 (or as root: it creates it)
#   tools/vcan-guest -- examples/vcan/run.sh  # anywhere else: in a QEMU guest that has vcan0
#
# It runs the venv's wmr-cosim of this checkout (.venv/bin/wmr-cosim; $WMR_COSIM to change) on the
# scenario next to this script, writes into $OUT (default runs/vcan-demo under the current
# directory): candump.log, plant.log, controllerK.log / .json and the plant side's run directory
# run/, and ends with the summary (examples/vcan/summary.py). Every process it started has ended
# when it exits; exit code 0 only if the plant side, every controller, candump and the summary
# succeeded. $WAIT: seconds the plant side waits for the controllers (default 600: their start-up
# under an emulated CPU); $END_WAIT: seconds a controller may take to exit after the plant side
# (default 30; with the END frame they exit at once). $SCENARIO: another scenario (default the one
# next to this script). $CONTROLLERS: the robots (1-based) to start a Python controller for (default
# every robot of the scenario); leave one out to drive it with your own node, which must announce
# itself as the plant side expects (docs/realtime.md).
set -u
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
iface=${1:-vcan0}
wmr=${WMR_COSIM:-$root/.venv/bin/wmr-cosim}
py=${WMR_PYTHON:-$root/.venv/bin/python}
out=${OUT:-$PWD/runs/vcan-demo}
wait_s=${WAIT:-600}
end_wait=${END_WAIT:-30}
scenario=${SCENARIO:-$here/scenario.toml}
say() { echo "vcan-demo: $*"; }
for x in "$wmr" "$py"; do
    if [ ! -x "$x" ]; then
        say "$x not found: install first (python3 -m venv .venv && .venv/bin/pip install -e .)" >&2
        exit 2
    fi
done
[ -f "$scenario" ] || { say "scenario $scenario not found" >&2; exit 2; }
scenario=$(cd "$(dirname "$scenario")" && pwd)/$(basename "$scenario")
# the scenario as every process reads it (and checked before anything starts): digest, robots, dt
hello=$("$wmr" handshake --args "$scenario") || exit 2
read -r _ n_robots _ <<< "$hello"
controllers=${CONTROLLERS-$(seq -s ' ' 1 "$n_robots")}
seen=""
for k in $controllers; do
    case $k in
        ''|*[!0-9]*) say "CONTROLLERS: '$k' is not a robot number (1 to $n_robots)" >&2; exit 2 ;;
    esac
    if [ "$k" -lt 1 ] || [ "$k" -gt "$n_robots" ]; then
        say "CONTROLLERS: robot $k is not in $scenario (1 to $n_robots)" >&2
        exit 2
    fi
    case " $seen " in *" $k "*) say "CONTROLLERS: robot $k twice" >&2; exit 2 ;; esac
    seen="$seen $k"
done
command -v candump >/dev/null || { say "candump not found: apt-get install can-utils" >&2; exit 2; }

# the interface: CAN FD (mtu 72) and up; created if it is a missing vcan and this is root
if [ ! -e "/sys/class/net/$iface" ]; then
    if [ "$(id -u)" = 0 ] && [ "${iface#vcan}" != "$iface" ]; then
        modprobe vcan 2>/dev/null
        ip link add dev "$iface" type vcan && ip link set "$iface" mtu 72 && ip link set up "$iface" \
            || { say "cannot create $iface" >&2; exit 2; }
        say "created $iface (vcan, CAN FD)"
    else
        say "no interface $iface here: as root this script creates a vcan; or run it in a guest that has one:" \
            "tools/vcan-guest -- examples/vcan/run.sh" >&2
        exit 2
    fi
fi
if [ "$(cat "/sys/class/net/$iface/mtu")" != 72 ]; then
    say "$iface is not CAN FD (mtu $(cat "/sys/class/net/$iface/mtu")): ip link set $iface mtu 72" >&2
    exit 2
fi
if [ $(( $(cat "/sys/class/net/$iface/flags") & 1 )) = 0 ]; then
    say "$iface is down: ip link set up $iface" >&2
    exit 2
fi

if [ -e "$out" ] && [ ! -e "$out/.vcan-demo" ]; then
    say "$out exists and is not a directory of this demo: set OUT to another one" >&2
    exit 2
fi
rm -rf "$out" && mkdir -p "$out" && touch "$out/.vcan-demo" || exit 2

pids=()
cleanup() {  # every process this script started ends with it
    for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null; done
    sleep 0.5
    for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null; done
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

t0=$(date +%s.%N)
since() { awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
rcvbuf=()
[ "$(id -u)" = 0 ] && rcvbuf=(-r 8388608)  # (a large receive buffer: a slow guest must not drop frames)
candump -L "${rcvbuf[@]}" "$iface" > "$out/candump.log" 2> "$out/candump.err" &
dump=$!
pids+=("$dump")
bus=(--scenario "$scenario" --bus "socketcan://$iface")
"$wmr" plant "${bus[@]}" --wait "$wait_s" --out "$out/run" > "$out/plant.log" 2>&1 &
plant=$!
pids+=("$plant")
ctl=()
ctl_k=()
for k in $controllers; do
    "$wmr" controller "${bus[@]}" --robot "$k" --idle-timeout "$wait_s" --stats "$out/controller$k.json" \
        > "$out/controller$k.log" 2>&1 &
    ctl+=("$!")
    ctl_k+=("$k")
    pids+=("$!")
done
echo "${pids[@]}" > "$out/pids"
say "candump, the plant side and ${#ctl[@]} controllers (robots ${ctl_k[*]}) started on $iface (logs in $out)"

wait "$plant"
plant_rc=$?
say "plant side ended after $(since) s (exit $plant_rc)"
failed=0
[ "$plant_rc" = 0 ] || { failed=1; tail -n 5 "$out/plant.log" | sed 's/^/  plant: /'; }
for i in "${!ctl[@]}"; do
    p=${ctl[$i]}
    k=${ctl_k[$i]}
    deadline=$(( $(date +%s) + end_wait ))
    while kill -0 "$p" 2>/dev/null && [ "$(date +%s)" -lt "$deadline" ]; do sleep 0.1; done
    if kill -0 "$p" 2>/dev/null; then
        say "controller $k still running $end_wait s after the plant side: stopped" >&2
        kill -TERM "$p"
        failed=1
    fi
    wait "$p"
    rc=$?
    say "controller $k ended after $(since) s (exit $rc)"
    [ "$rc" = 0 ] || { failed=1; tail -n 3 "$out/controller$k.log" | sed 's/^/  controller: /'; }
done
sleep 0.2  # the last frames into candump's file
kill -INT "$dump"
wait "$dump"
dump_rc=$?
[ "$dump_rc" = 0 ] || { say "candump failed (exit $dump_rc): $(head -n 1 "$out/candump.err")" >&2; failed=1; }
pids=()
echo
grep -v '^  \[' "$out/plant.log"  # the plant side's run summary (without its progress lines)
"$py" "$here/summary.py" "$out" || failed=1
say "every process ended; $([ "$failed" = 0 ] && echo "all parts succeeded" || echo "a part failed (above)")"
exit "$failed"
