# Training config of the OUTDOOR (LiDAR) decision model: train_default.yaml with the network's cells, the point
# budget, the fit features, the front end's evidence and the rigid inputs set for spinning-LiDAR scans
# (MODEL_CARD.md has the shipped model's exact commands).
# Build its data with the outdoor preset (30 cm voxel, 5 deg / 60 cm), from real scans (docs/REAL_DATA.md) and
# simulated drives:
#   simulate --kind outdoor --lidar mixed --plane-cuts 4 --self-similar-loops 2 ... --out sim_outdoor
#   build_dataset --data sim_outdoor --preset outdoor ... --out data_outdoor
#   train --config config/train_outdoor.yaml --data data_outdoor --out run_outdoor

# data and split
seed: 0                      # fixes the 80 / 20 split (by source pair), batch order and augmentation
validation_fraction: 0.2

# schedule: epochs over the training split, optionally capped by a number of optimiser steps (0 = no cap)
epochs: 4
max_iterations: 0
max_minutes: 0               # end the run (validate + checkpoint) after this long; 0 = no limit
batch_size: 8
learning_rate: 0.002         # AdamW, decayed exponentially to final_learning_rate_fraction over the run
final_learning_rate_fraction: 0.05
weight_decay: 0.0001
grad_clip: 10.0

# class balance (the paper's set is 1 : 3.7 correct : wrong): weighted_loss | sampler | none
balance: weighted_loss

# augmentation of the whole merged cloud: rotation z | so3 | none, scale in [1 - scaling, 1 + scaling], jitter (m)
rotation: z
scaling: 0.05
jitter_m: 0.02   # LiDAR range noise is ~2 cm

# loss weight per kind of sample: the near misses (wrong by 1-3 x the criterion) count twice
kind_weights:
  wrong_large_overlap_small_error: 2.0
  wrong_small_overlap_small_error: 2.0

# resumable checkpoints (RUN/last.pt) every N optimiser steps; best.pt by best_metric on the validation split
checkpoint_every: 50
best_metric: roc_auc        # threshold-free; or average_accuracy (the paper's "average"), balanced_accuracy, ...

# fine-tuning: start from this checkpoint's network, caps, scale and weights (fresh optimiser and schedule), e.g.
# init_from: dpcr_ros/weights/decision_kpcnn.pt
init_from: ""

# machine
num_workers: 1               # DataLoader workers computing subsampling + neighbours
threads: 2                   # torch threads per process
device: auto                 # auto | cpu | cuda | cuda:N

# neighbour caps per level, calibrated on training samples (KPConv keeps ~90 % of neighbourhoods untouched)
calibration_samples: 100
cap_percentile: 90.0

# network (KPCNN) for LiDAR: 1 m first cell (a 64-beam scan within 35 m is ~2.6k cells), widths 48 -> 384 (chosen by
# the measured step budget: benchmarks/bench_train_step.py, 0.80 s a step on 2 cores against 0.66 s for 32 -> 256
# and 1.29 s for 64 -> 512), scale 1 (cells in metres). The point budget (dpcr_ros/point_budget.py) keeps the merged
# cloud within 35 m of the target's sensor, where the two scans meet (2 m columns), and at most 2,000 points. The fit
# features (dpcr_ros/fit_features.py) give each point the distance to the other scan at the 30 cm the clouds are
# scored at: 1 - d / 45 cm and 1 - d / 1.2 m (twice KITTI's 60 cm), clipped at 0.
model:
  first_cell_m: 1.0
  widths: [48, 96, 192, 384]
  head_width: 384
  blocks_per_level: 2
  scale: 1.0
  point_budget:
    radius_m: 35.0
    meeting_cell_m: 2.0
    max_points: 2000
    min_points: 200
  fit_features:
    near_m: 0.45
    far_m: 1.2
  # the front end's evidence (dpcr_ros/evidence.py): the FPFH matches' residuals under the hypothesis at SC2's
  # outdoor inlier threshold, from the preset's front end (30 cm voxel, 2,000 matches) when a caller gives none
  evidence:
    inlier_m: 0.6
    voxel_m: 0.3
    max_matches: 2000
  # the source gridded in its own frame and the budget's subset by fixed priorities (model.DecisionModelConfig)
  rigid_inputs: true
