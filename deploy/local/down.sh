#!/usr/bin/env bash
# Stop what deploy/local/up.sh started on this machine (router, workers), children included.
set -uo pipefail
cd "$(dirname "$0")/../.."
pids=.skillbus/local.pids
[ -f "$pids" ] || { echo "down.sh: nothing started by up.sh"; exit 0; }
while read -r pid; do
  [ -n "$pid" ] && kill -TERM -- "-$pid" 2>/dev/null
done < "$pids"
for _ in $(seq 50); do
  alive=0
  while read -r pid; do
    [ -n "$pid" ] && kill -0 -- "-$pid" 2>/dev/null && alive=1
  done < "$pids"
  [ $alive = 0 ] && break
  sleep 0.1
done
while read -r pid; do
  [ -n "$pid" ] && kill -KILL -- "-$pid" 2>/dev/null
done < "$pids"
rm -f "$pids"
echo "down.sh: stopped"
