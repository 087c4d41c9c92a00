#!/bin/bash
# Start `up --oracle`, wait until live, SIGKILL `up`, count its children still alive 1 s later
# (their pids from OUT/supervisor.json).
set -u
OUT=$(mktemp -d); P=$((20000 + RANDOM % 20000)); G=$((P + 1))
"${PYTHON:-python}" -m services up --oracle --port $P --gateway-port $G --out "$OUT" > "$OUT/up.log" 2>&1 &
UP=$!
for i in $(seq 1 240); do grep -q "processes are live" "$OUT/up.log" && break; sleep 0.5; done
PIDS=$("${PYTHON:-python}" -c "import json,sys;print(' '.join(str(p['pid']) for p in json.load(open(sys.argv[1]))['processes']))" "$OUT/supervisor.json")
# alive: exists and is not a zombie (a killed child whose new parent has not reaped it yet)
alive() {
  n=0
  for p in $PIDS; do
    st=$(awk '/^State:/ {print $2}' /proc/$p/status 2>/dev/null)
    [ -n "$st" ] && [ "$st" != Z ] && n=$((n+1))
  done
  echo $n
}
echo "children: $(echo $PIDS | wc -w), alive before: $(alive)"
kill -9 $UP
sleep 1
echo "alive 1 s after SIGKILL of up: $(alive)"
for p in $PIDS; do kill -9 $p 2>/dev/null; done
rm -rf "$OUT"
