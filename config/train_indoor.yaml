# Training config of the INDOOR (RGB-D) decision model: train_default.yaml with the fit features, the front end's
# evidence and the rigid inputs set for RGB-D fragments and frames on a 5 cm voxel (MODEL_CARD.md has the shipped
# model's exact commands). Build its data with the indoor preset from real scans (docs/REAL_DATA.md) and
# simulated rooms:
#   python -m dpcr_ros.data "pool:POOL?kind=indoor" --out real_indoor
#   build_dataset --format shared --data real_indoor/train --out ds_real_indoor --boundary-share 0.375 ...
#   train --config config/train_indoor.yaml --data ds_real_indoor ds_sim_indoor --out run_indoor
# Every key can be overridden on the command line: train --data DIR --out RUN --set key=value (model.key=value nests).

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
jitter_m: 0.003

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

# network (KPCNN): the paper's is first_cell_m 0.05, widths [64, 128, 256, 512, 1024], head_width 1024;
# this smaller default is the shipped model's and trains on 2 CPU cores (10 cm: ~2.6k points per 3DMatch-like
# merged cloud at level 0; the paper's 5 cm gives ~4x as many). scale multiplies the merged cloud first (paper: 0.4
# on ETH).
model:
  first_cell_m: 0.10
  widths: [32, 64, 128, 256]
  head_width: 256
  blocks_per_level: 2
  scale: 1.0
  # the fit features (dpcr_ros/fit_features.py): 1 - d / 7.5 cm (1.5 voxels) and 1 - d / 60 cm (twice the 30 cm
  # criterion), clipped at 0
  fit_features:
    near_m: 0.075
    far_m: 0.6
  # the front end's evidence (dpcr_ros/evidence.py): the FPFH matches' residuals under the hypothesis at SC2's
  # indoor inlier threshold, from the preset's front end (5 cm voxel, 8,000 matches) when a caller gives none
  evidence:
    inlier_m: 0.1
    voxel_m: 0.05
    max_matches: 8000
  # the source gridded in its own frame (model.DecisionModelConfig)
  rigid_inputs: true
