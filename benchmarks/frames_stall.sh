#!/bin/bash
# The frames' stall (issue 30): the hump to t = 2 s through the CLI, with the default frames
# (every 0.5 s) and with none between start and end, on an old commit (a git worktree, OLD)
# and on this tree, alternated, two rounds. Wall time of the whole command.
#   git worktree add /tmp/old 63d2ed1 && OLD=/tmp/old bash benchmarks/frames_stall.sh
set -u
NEW="$(cd "$(dirname "$0")/.." && pwd)"
PY="$NEW/.venv/bin/python"
for round in 1 2; do
  for tree in old new; do
    if [ $tree = old ]; then R="$OLD"; else R="$NEW"; fi
    for fi in default 100; do
      out=/tmp/frames_stall_${tree}_${fi}_$round; rm -rf "$out"
      extra=""; [ $fi = 100 ] && extra="--set run.frame_interval=100"
      t0=$(date +%s.%N)
      (cd "$R" && PYTHONPATH="$R" "$PY" -m jisph run ozmen_cagatay_2014 --t-end 2 --out "$out" $extra > /dev/null 2>&1)
      rc=$?
      t1=$(date +%s.%N)
      echo "$tree frames=$fi round=$round rc=$rc wall=$(echo "$t1 - $t0" | bc)"
    done
  done
done
