#!/usr/bin/env bash
# A cluster on this host that outlives single jobs: a router, one sampler per
# core, one planner. Submit jobs with `abcrl run --connect tcp/127.0.0.1:PORT ...`.
# Stop with Ctrl-C (every child gets SIGTERM).
#
#   deploy/local-cluster.sh [PORT] [SAMPLERS] [PLANNERS]
set -euo pipefail
PORT=${1:-7447}
SAMPLERS=${2:-$(nproc)}
PLANNERS=${3:-1}
ABCRL=${ABCRL:-abcrl}
ENDPOINT="tcp/127.0.0.1:${PORT}"
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1

pids=()
cleanup() { kill -TERM "${pids[@]}" 2>/dev/null || true; wait; }
trap cleanup EXIT INT TERM

"$ABCRL" router --listen "$ENDPOINT" & pids+=($!)
for _ in $(seq 50); do (exec 3<>/dev/tcp/127.0.0.1/"$PORT") 2>/dev/null && break; sleep 0.1; done
for i in $(seq 1 "$SAMPLERS"); do "$ABCRL" sampler --connect "$ENDPOINT" --name "sampler-$(hostname -s)-$i" & pids+=($!); done
for i in $(seq 1 "$PLANNERS"); do "$ABCRL" planner --connect "$ENDPOINT" --name "planner-$(hostname -s)-$i" & pids+=($!); done
echo "cluster up on $ENDPOINT: $SAMPLERS sampler(s), $PLANNERS planner(s); Ctrl-C stops it" >&2
wait
