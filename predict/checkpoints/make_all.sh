#!/usr/bin/env bash
# Rebuild every shipped checkpoint with `covert train` (sequentially, one torch thread, niced).
# Run from the repository root with the virtual environment active. Budgets are wall-clock.
set -euo pipefail
D=predict/checkpoints
T="nice -n 10 covert train --threads 1 --sigma 5 --seed 0 --train-runs 3000 --windows-per-run 12 --val-runs 400 --augment"
# the default gkae: one any-L model for L = 1..64, 2D and 3D (predict.gkae_any; its own data mixture).
# Wall time 35 min on the shared 2-core machine (--minutes counts the data): 6 min simulating + tracking
# the mixture, 29 min training (the shipped file: data cached from a first try, then 29 min, 39 epochs).
nice -n 10 covert train --threads 1 --method gkae --sigma 5 --seed 0 --train-runs 2400 --windows-per-run 8 \
  --val-runs 64 --minutes 35 --epochs 1000 --out $D/gkae_any.pt
# then the shipped file: a fine-tune of that one on fresh data (seed block 1, today's tracker) with more
# small-L swarms (MIX_SMALL_L), selection on the swarm at L = 2, 4, 10 and the trained families (not
# near_hover); 21 min of training, 74 epochs, best validation at epoch 64 (its data, 4 min to make, were
# cached by a first 5-min try with lr 1e-3; --minutes counts the data, so without the cache ~60 epochs).
nice -n 10 python - <<'PY'
import torch
from predict.checkpoint import save_checkpoint
from predict.gkae_any import train_any
torch.set_num_threads(1)
ck = train_any("gkae", minutes=21, epochs=1000, seed=1, train_runs=2400, windows_per_run=8, sigma_m=5.0,
               val_runs=64, lr=5e-4, nodes_per_batch=512, init_from="predict/checkpoints/gkae_any.pt",
               mix="small_l", val_swarm_uavs=(2, 4, 10), select_exclude=("near_hover",))
save_checkpoint(ck, "predict/checkpoints/gkae_any.pt")
PY
# then two more fine-tunes for L = 2 (it was 0.33x cv): (a) 30 min on fresh data (seed block 2) with
# the swarm at L = 2..3 weighted up (MIX_L2), selection on the swarm at L = 2 (weight 2), 4, 10 and
# circles, waypoints: 47 epochs, best at 45 (data 3 min); (b) 14 min from (a) on seed block 3 with the
# trained families at L = 2..3 too (MIX_L2F: (a) had made circles, loiter at L = 2 worse) and circles,
# waypoints at L = 2 in the selection: 12 epochs, best at 11 (data 8.5 min on the loaded machine).
nice -n 10 python - <<'PY'
import torch
from predict.checkpoint import save_checkpoint
from predict.gkae_any import train_any
torch.set_num_threads(1)
common = dict(epochs=1000, train_runs=2400, windows_per_run=8, sigma_m=5.0, val_runs=64, nodes_per_batch=512,
              val_swarm_uavs=(2, 4, 10), select_exclude=("near_hover",), select_weights={"swarm_L2": 2.0})
a = train_any("gkae", minutes=30, seed=2, lr=5e-4, init_from="predict/checkpoints/gkae_any.pt", mix="l2", **common)
save_checkpoint(a, "predict/checkpoints/gkae_any_l2.pt")
b = train_any("gkae", minutes=14, seed=3, lr=3e-4, init_from="predict/checkpoints/gkae_any_l2.pt", mix="l2f",
              val_family_uavs=(2, 4), **common)
save_checkpoint(b, "predict/checkpoints/gkae_any.pt")
PY
rm -f $D/gkae_any_l2.pt
# gkae_l4: the fixed-L GKAE that was the default before (the same weights, renamed from gkae_L4_*d.pt)
$T --method gkae_l4        --dims 3 --uavs 4 --minutes 55 --epochs 600 --train-runs 6000 --out $D/gkae_l4_L4_3d.pt
$T --method gkae_l4        --dims 2 --uavs 4 --minutes 10 --epochs 400 --out $D/gkae_l4_L4_2d.pt
$T --method gkae_paper     --dims 3 --uavs 4 --minutes 8  --epochs 400 --out $D/gkae_paper_L4_3d.pt
$T --method gkae_positions --dims 3 --uavs 4 --minutes 5  --epochs 400 --out $D/gkae_positions_L4_3d.pt
$T --method lstm_ae        --dims 3 --uavs 4 --minutes 55 --epochs 600 --train-runs 6000 --out $D/lstm_ae_L4_3d.pt
for m in rnn gru lstm bilstm; do
  $T --method $m           --dims 3 --uavs 4 --minutes 3  --epochs 400 --out $D/${m}_L4_3d.pt
done
