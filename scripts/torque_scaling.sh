#!/usr/bin/env bash
# The horizon-scaling table of docs/performance.md (section 7): C baseline N against C nh (M, N - M)
# on the torque pendulum, M = N / 4, each N with its own state network. N = 60 uses the shipped
# network; N = 50 and N = 80 are trained here (data and networks under OUT, not in the package).
#
#   bash scripts/torque_scaling.sh [OUT]        # default OUT: out/torque_scaling
#
# About 25 minutes on this 2-core machine when loaded (datagen and training with 2 workers);
# a step whose output exists is skipped, so a second run only redoes the bench.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/torque_scaling}
NH=.venv/bin/nhcodegen
MODEL=examples/models/torque_pendulum.py
mkdir -p "$OUT"

# M tail samples val epochs batch seed: the recipe of each network (what fitted a swing-up)
network() {
    local m=$1 tail=$2 samples=$3 val=$4 epochs=$5 batch=$6 seed=$7
    local data="$OUT/torque_${m}_${tail}.npz" models="$OUT/models_${m}_${tail}"
    [ -f "$data" ] || "$NH" datagen --problem "$MODEL" --horizon "$m" --tail "$tail" --engine c --gamma 0.5 \
        --samples "$samples" --val "$val" --fresh-prob 0.03 --seed "$seed" --workers 2 -o "$data" >&2
    [ -f "$models/torque_pendulum_state_${m}_${tail}_train.json" ] || "$NH" train --data "$data" --kind state \
        --seeds 2 --keep 2 --epochs "$epochs" --batch-size "$batch" --workers 2 --anchor -o "$models" >&2
    # the best seed by closed loop (train ranks them)
    .venv/bin/python -c "import json, os, sys; print(os.path.join(sys.argv[2], os.path.basename(json.load(open(sys.argv[1]))['best'])))" \
        "$models/torque_pendulum_state_${m}_${tail}_train.json" "$models"
}

N50=$(network 12 38 20000 2000 1500 512 2)
N80=$(network 20 60 20000 2000 1500 512 2)
"$NH" bench --problem "$MODEL" --scaling-only \
    --scaling "50=$N50,60=nhcodegen/data/torque_pendulum_state_15_45.npz,80=$N80" -o "$OUT/bench" | tee "$OUT/scaling.txt"

# The same builds, each closed loop in its own process (main_nhmpc 250, its own solve times), three
# runs alternating baseline and nh; per step the minimum over the runs. In one process (the bench
# above) the controller loaded second pays IPOPT's timers (docs/performance.md, section 7).
echo "standalone (main_nhmpc 250, per-step minimum of 3 runs): N, M, baseline median ms / iterations, nh median ms / iterations, median of per-step ratios" | tee -a "$OUT/scaling.txt"
for pair in "50 12 38" "60 15 45" "80 20 60"; do
    set -- $pair
    for r in 1 2 3; do
        "$OUT/bench/scaling_baseline_$1/main_nhmpc" 250 > "$OUT/standalone_baseline_$1.$r.csv"
        "$OUT/bench/scaling_nh_$2_$3/main_nhmpc" 250 > "$OUT/standalone_nh_$1.$r.csv"
    done
    .venv/bin/python - "$OUT" "$1" "$2" <<'PY' | tee -a "$OUT/scaling.txt"
import sys
import numpy as np
out, N, M = sys.argv[1:]
def runs(kind):
    rows = [np.loadtxt(f"{out}/standalone_{kind}_{N}.{r}.csv", delimiter=",", comments="#", skiprows=1, usecols=(2, 3), ndmin=2) for r in (1, 2, 3)]
    k = min(len(a) for a in rows)
    return rows[0][:k, 0], np.min([a[:k, 1] for a in rows], axis=0)
(ib, tb), (i_n, tn) = runs("baseline"), runs("nh")
k = min(len(tb), len(tn))
print(f"{N} {M} {np.median(tb):.3f} / {int(ib.sum())} {np.median(tn):.3f} / {int(i_n.sum())} {np.median(tb[:k] / tn[:k]):.2f}x")
PY
done

# the same builds' closed loops in instructions (valgrind callgrind; load-independent, whole loop)
if command -v valgrind > /dev/null; then
    instructions() {
        valgrind --tool=callgrind --callgrind-out-file="$1.callgrind" "$1/main_nhmpc" 250 > /dev/null 2>&1
        awk '/^summary:/ {print $2; exit}' "$1.callgrind"
    }
    echo "instructions of main_nhmpc 250 (callgrind): N, baseline, nh, baseline / nh" | tee -a "$OUT/scaling.txt"
    for pair in "50 12 38" "60 15 45" "80 20 60"; do
        set -- $pair
        b=$(instructions "$OUT/bench/scaling_baseline_$1")
        n=$(instructions "$OUT/bench/scaling_nh_$2_$3")
        echo "$1 $b $n $(awk -v b="$b" -v n="$n" 'BEGIN {printf "%.2fx", b / n}')" | tee -a "$OUT/scaling.txt"
    done
fi
