# The embedded default: the U-MVS chain on the synthetic CPU dataset, 2 Ray Train
# workers, a local MLflow store. `umvs demo` runs this.
# A failed worker group restarts once from the stage's last checkpoint (the
# preset's runtime.max_failures).
preset: tiny_cpu
data: outputs/demo/data
out: outputs/demo/pipeline
experiment: umvs-demo
name: demo
workers: 2
cpus_per_worker: 1.0
stages:
  flow:
    # Fine-tuned from the RGB2Flow that bench/flow_prior.py trained on other synthetic
    # scenes (864 steps): from scratch, the demo's 36 steps left it about as good as zero
    # flow (EPE ratio 1.13), and L_fc then reads noise (bench/RESULTS.md, #14). On a
    # user's photographs `umvs demo --data` trains it from scratch (jobs/demo.py).
    init_checkpoint: shipped:rgb2flow_synthetic
    schedule: {epochs: 2}
  # Every depth stage ends by recomputing BatchNorm's running statistics for its final
  # weights over 16 training batches per worker: after a few dozen steps the running
  # average still lags the weights, and the evaluated (and pseudo-labelling) model is
  # not the trained one (bench/RESULTS.md, #14).
  pretrain:
    schedule: {epochs: 3, bn_recalibration_batches: 16}
  posttrain:
    schedule: {epochs: 2, bn_recalibration_batches: 16}
    # No augmentation on the synthetic scenes at this budget (36 steps): with the paper's,
    # post-training's cloud was less complete than pre-training's (bench/RESULTS.md, #14).
    # On a user's photographs `umvs demo --data` puts the paper's back (jobs/demo.py).
    # ξ in squared depth-plane intervals: in squared millimetres (the paper's, for its
    # 2.65 mm planes) it kept σ < 1.1 mm of these 32 planes' ~17 mm on the real DTU
    # scan, which only the flat background met (2 % of the object's pixels, 20 % of the
    # rest), and post-training learnt the background (bench/RESULTS.md, #14). ξ = 0.84
    # is the paper's filter in these units: its σ < 1.1 mm is 0.41 of its planes, and
    # exp(-0.41²) = 0.84; 0.3 here (σ < 1.1 planes) kept 99.9 % of the synthetic pixels
    # and cost the post-trained depth accuracy (bench/RESULTS.md, #14).
    # L'_ssp weighs as much as L_uc (the authors' code: 0.1 x L'_ssp): on the synthetic
    # demo depth MAE 8.33 -> 7.99, completeness 5.51 -> 5.40 mm at accuracy 1.625 ->
    # 1.613 mm (bench/RESULTS.md, #14).
    loss:
      augment: {brightness: 0.0, contrast: 0.0, saturation: 0.0, gamma_range: [1.0, 1.0], noise_std: 0.0, mask_probability: 0.0}
      self_training: {uncertainty_unit: interval, xi: 0.84, stage1_weight: 1.0}
  supervised:
    schedule: {epochs: 3, bn_recalibration_batches: 16}
label:
  T: 20
evaluate:
  num_views: 3
  mc_samples: 20
  # The threshold drops at most 60 % of a view's pixels: on real photographs this
  # chain's confidence is low everywhere (median 0.16 on DTU), and 0.3 alone kept a
  # tenth of them (bench/RESULTS.md, #14); on the synthetic scenes it drops less.
  # Then no point where the image is flat (luminance std over 5x5 depth pixels under
  # 0.01, ~2.5 grey levels): a depth on the Middlebury rings' black backdrop is the
  # network's extrapolation, a floater in the cloud (bench/RESULTS.md, #14).
  fusion: {min_consistent_views: 2, confidence_threshold: 0.3, max_confidence_drop: 0.6, min_texture: 0.01}
  # Each model's clouds again at confidence tests that drop these shares of a view's
  # pixels: one setting puts two models whose confidences rank pixels differently at
  # different points of their trade-offs, so the report and MLflow compare them along
  # it too (bench/RESULTS.md, #14).
  tradeoff_drops: [0.0, 0.2, 0.4, 0.6, 0.8]
