#!/bin/bash
# The evaluation issue's measurements, one after another on the otherwise idle machine (2 cores):
# the full protocol and the sequential test on a policy, then 10-minute cpu / ppo runs, --quick on each
# (timed), the full protocol on each (side by side, one thread each), and one report across all.
#   bash benchmarks/evaluation_measurements.sh [POLICY] [OUT]   (default: the shipped flat policy, ./eval_measurements)
set -ex
P=${1:-policies/flat_move_p3o.pt}
OUT=${2:-eval_measurements}
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
mkdir -p "$OUT"
/usr/bin/time -v mujica eval --policy "$P" --out "$OUT/flat_full" --label "flat (bench learn, 45 min)" > "$OUT/flat_full.log"
mujica eval --policy "$P" --sequential --out "$OUT/flat_full" --label "flat (bench learn, 45 min)"
mujica train --preset cpu --minutes 10 --set "log_root='$OUT/runs'" --set "run_name='cpu10'" --set env.num_threads=1 > "$OUT/train_cpu.log" &
mujica train --preset ppo --minutes 10 --set "log_root='$OUT/runs'" --set "run_name='ppo10'" --set env.num_threads=1 > "$OUT/train_ppo.log" &
wait
C=$(ls -d "$OUT"/runs/*cpu10)/policy.pt
Q=$(ls -d "$OUT"/runs/*ppo10)/policy.pt
/usr/bin/time -v mujica eval --policy "$C" --quick --out "$OUT/cpu_quick" --label "cpu preset (10 min)"
/usr/bin/time -v mujica eval --policy "$Q" --quick --out "$OUT/ppo_quick" --label "ppo preset (10 min)"
mujica eval --policy "$C" --out "$OUT/cpu_full" --num-threads 1 --label "cpu preset (10 min)" > "$OUT/cpu_full.log" &
mujica eval --policy "$Q" --out "$OUT/ppo_full" --num-threads 1 --label "ppo preset (10 min)" > "$OUT/ppo_full.log" &
wait
mujica eval --policy "$C" --sequential --out "$OUT/cpu_full" --label "cpu preset (10 min)"
mujica eval --policy "$Q" --sequential --out "$OUT/ppo_full" --label "ppo preset (10 min)"
mujica report "$OUT/flat_full" "$OUT/cpu_full" "$OUT/ppo_full" --out "$OUT/report"
