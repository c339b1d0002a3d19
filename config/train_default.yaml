# Training config of the decision model (dpcr_ros.train; paper Sec. 3.3 / ALGORITHMS.md section 4): the paper's
# model (geometry only) at a CPU's size. config/train_indoor.yaml and train_outdoor.yaml are the shipped models'.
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
