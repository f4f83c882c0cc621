#!/usr/bin/env bash
# Issue 29's diagnosis queue on a 2-core machine: two lanes side by side, one torch thread and
# one simulator worker each (two 2-thread processes on two cores would make OpenMP spin against
# each other). Every run resumes from its last checkpoint and skips the evaluations it has, so
# rerunning this after an interruption loses at most ckpt-every steps per lane.
#   experiments/diagnose_queue.sh [python]     # logs: experiments/runs/libero_object/lane_*.log
set -euo pipefail
cd "$(dirname "$0")"
py=${1:-python}
out=runs/libero_object
mkdir -p "$out"
common=(--setup libero_object --seed 0 --steps 15000 --ckpt-every 1000 --threads 1 --workers 1
        --eval-steps 1000 2000 4000 8000 --eval-episodes 10 --final-episodes 50 --raw)
nohup "$py" diagnose.py "${common[@]}" \
  --variants mode,mode_task_table,mode_topk_routing,mode_d256 >> "$out/lane_a.log" 2>&1 &
echo "lane a: pid $!"
nohup "$py" diagnose.py "${common[@]}" \
  --variants dense_active,dense_active_task_table,mode_25demos,dense_active_d256 \
  >> "$out/lane_b.log" 2>&1 &
echo "lane b: pid $!"
