# The paper's MVSNet recipe on DTU (MVSNet's preprocessed training set in
# <data>/dtu_train, the test layout in <data>/test, DTU's evaluation files in
# <data>/eval): 4 GPU workers, 10 + 10 epochs, 640x512, 7 views, 192 planes, T = 20.
# On a cluster, `out` must be storage every node sees (NFS).
# Ray Train restarts a stage's failed worker group up to 3 times (the preset's
# runtime.max_failures), each time from the stage's last checkpoint.
preset: mvsnet_dtu
data: /data/dtu
out: /shared/umvs/mvsnet_dtu
experiment: umvs-mvsnet-dtu
name: mvsnet-dtu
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
