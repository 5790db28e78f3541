# The paper's CasMVSNet recipe on DTU: 4 GPU workers, 16 + 16 epochs, 48/32/8
# hypotheses with interval ratios 4/2/1, MC-Dropout in stage 1, T = 20.
# Ray Train restarts a stage's failed worker group up to 3 times (the preset's
# runtime.max_failures), each time from the stage's last checkpoint.
preset: casmvsnet_dtu
data: /data/dtu
out: /shared/umvs/casmvsnet_dtu
experiment: umvs-casmvsnet-dtu
name: casmvsnet-dtu
workers: 4
gpus_per_worker: 1.0
cpus_per_worker: 4.0
# Those are the resources of every step: each training worker, labelling actor,
# flow-cache task and evaluation task asks for 1 GPU + 4 CPUs (fusion: the CPUs).
# Change one step under resources:, e.g.  resources: {label: {workers: 8}}
label:
  T: 20
evaluate:
  num_views: 5
  mc_samples: 20
