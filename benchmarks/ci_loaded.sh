#!/usr/bin/env bash
# The suite under load: N (default 5) consecutive `.ci/run` on fresh clones of this
# repository at REV (default HEAD, read once at the start, so commits made meanwhile
# do not change what is proved), beside one busy CPU loop. One line per run in
# ci_loaded.txt.
#   bash benchmarks/ci_loaded.sh [N] [REV]
set -u
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
rev=$(git -C "$repo" rev-parse "${2:-HEAD}") || exit 2
python3 -c "while True: pass" &
hog=$!
trap 'kill $hog' EXIT
for i in $(seq 1 "${1:-5}"); do
  rm -rf "$work/clone" && git clone -q "$repo" "$work/clone" && git -C "$work/clone" checkout -q "$rev"
  start=$(date +%s)
  (cd "$work/clone" && CI=true bash .ci/run > "$work/run-$i.log" 2>&1)
  rc=$?
  echo "run $i rev $(git -C "$work/clone" rev-parse --short HEAD) rc $rc" \
       "$(( $(date +%s) - start )) s load $(cut -d' ' -f1-3 /proc/loadavg)" \
       "$(grep -E '[0-9]+ (passed|failed)' "$work/run-$i.log" | tail -1)" | tee -a ci_loaded.txt
done
echo "logs in $work"
