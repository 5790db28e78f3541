# A smoke-test size of the whole chain (tests and `umvs demo --preset micro`):
# a few steps per stage on the micro synthetic set.
# A failed worker group restarts once from the stage's last checkpoint (the
# preset's runtime.max_failures).
preset: tiny_cpu
data: outputs/micro/data
out: outputs/micro/pipeline
experiment: umvs-micro
name: micro
workers: 2
stages:
  flow:
    schedule: {epochs: 1, max_steps_per_epoch: 2}
    model: {flow: {pyramid_channels: [8, 8, 16, 16, 24, 24]}}
  pretrain:
    schedule: {epochs: 1, max_steps_per_epoch: 2, val_max_batches: 1, bn_recalibration_batches: 2}
    data: {train: {num_depths: 16}, val: {num_depths: 16}}
    model: {mvsnet: {num_depths: 16}}
  posttrain:
    schedule: {epochs: 1, max_steps_per_epoch: 2, val_max_batches: 1, bn_recalibration_batches: 2}
    data: {train: {num_depths: 16}, val: {num_depths: 16}}
    model: {mvsnet: {num_depths: 16}}
  supervised:
    schedule: {epochs: 1, max_steps_per_epoch: 2, val_max_batches: 1, bn_recalibration_batches: 2}
    data: {train: {num_depths: 16}, val: {num_depths: 16}}
    model: {mvsnet: {num_depths: 16}}
  semisupervised:
    schedule: {epochs: 1, max_steps_per_epoch: 2, val_max_batches: 1}
    data: {train: {num_depths: 16}, val: {num_depths: 16}}
    model: {mvsnet: {num_depths: 16}}
label:
  T: 4
evaluate:
  num_views: 3
  mc_samples: 4
  fusion: {min_consistent_views: 1, confidence_threshold: 0.0}
  tradeoff_drops: [0.0, 0.5]
