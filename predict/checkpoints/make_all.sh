#!/usr/bin/env bash
# Rebuild every shipped checkpoint with `covert train` (sequentially, one torch thread, niced).
# Run from the repository root with the virtual environment active. Budgets are wall-clock.
set -euo pipefail
D=predict/checkpoints
T="nice -n 10 covert train --threads 1 --sigma 5 --seed 0 --train-runs 3000 --windows-per-run 12 --val-runs 400 --augment"
$T --method gkae           --dims 3 --uavs 4 --minutes 55 --epochs 600 --train-runs 6000 --out $D/gkae_L4_3d.pt
$T --method gkae           --dims 2 --uavs 4 --minutes 10 --epochs 400 --out $D/gkae_L4_2d.pt
$T --method gkae_paper     --dims 3 --uavs 4 --minutes 8  --epochs 400 --out $D/gkae_paper_L4_3d.pt
$T --method gkae_positions --dims 3 --uavs 4 --minutes 5  --epochs 400 --out $D/gkae_positions_L4_3d.pt
$T --method lstm_ae        --dims 3 --uavs 4 --minutes 55 --epochs 600 --train-runs 6000 --out $D/lstm_ae_L4_3d.pt
for m in rnn gru lstm bilstm; do
  $T --method $m           --dims 3 --uavs 4 --minutes 3  --epochs 400 --out $D/${m}_L4_3d.pt
done
