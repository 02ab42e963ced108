#!/usr/bin/env bash
# The quick fit (`valvejax identify --fit Fc,Fs --multistart 0 --max-iter 8`) on 64 of bench_fleet.py's logs at two
# commits side by side on one core (core 1), three alternating runs, each commit with its own cache (worktrees
# and outputs under /tmp/w/qa). Kept as it ran on 2026-12-21 for `results/bench_fleet.md`'s last-but-one section:
#     bash benchmarks/quick_fit_two_commits.sh
set -e
mkdir -p /tmp/w/qa && cd /tmp/w/qa
. /work/main/.venv/bin/activate
python - <<'PY'
import sys, os
sys.path.insert(0, "/work/main/benchmarks"); sys.path.insert(0, "/work/main/tests")
import bench_fleet as B
logs = B.make_logs("/tmp/w/qa/logs", 64)
open("/tmp/w/qa/list", "w").write("\n".join(logs))
PY
for v in c47c900 e1a833b; do
  rm -rf /tmp/w/qa/wt_$v; git -C /work/main worktree add --detach -q /tmp/w/qa/wt_$v $v
done
for rep in 1 2 3; do
for v in c47c900 e1a833b; do
  export PYTHONPATH=/tmp/w/qa/wt_$v VALVEJAX_CACHE_DIR=/tmp/w/qa/cache_$v
  rm -rf /tmp/w/qa/out_$v
  /usr/bin/time -f "$v rep$rep wall %e user %U" taskset -c 1 python -m valvejax identify $(cat /tmp/w/qa/list) --fit Fc,Fs --multistart 0 --max-iter 8 --out /tmp/w/qa/out_$v > /dev/null 2>/tmp/w/qa/err_$v || true
  tail -1 /tmp/w/qa/err_$v
done; done
python - <<'PY'
import csv
a=list(csv.DictReader(open("/tmp/w/qa/out_c47c900/summary.csv"))); b=list(csv.DictReader(open("/tmp/w/qa/out_e1a833b/summary.csv")))
print(len(a), len(b), a[0].keys())
print(sum(x["Fc"]==y["Fc"] for x,y in zip(a,b)) if "Fc" in a[0] else "")
PY
