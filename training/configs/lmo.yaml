# FCGF6D on LM-O, the paper's setting (DESIGN.md "Method parameters"); a GPU run.
# Samples: python -m training.samples --split <pbr split> --out data/samples_lmo_train --models data/lmo/models
name: lmo
seed: 0
batch_size: 8                # pairs per step (per process under torchrun)
max_steps: 75000             # ~12 epochs of 50k PBR frames at batch 8 (one instance per draw)
data:
  train_dir: data/samples_lmo_train
  val_dir: data/samples_lmo_val
  voxel_mm: 2.0              # Q
  scene_points: 50000        # V_S (voxels, sampled after voxelising, as the service does)
  object_points: 4096        # V_O
  use_rgb: true
  crop: false                # whole scenes
  num_workers: 8
mining:
  tau_p_mm: 4.0
  max_positives: 1000
  safety: object             # tau_N = t_scale x object diameter
  t_scale: 0.1
loss:
  kind: hardest_contrastive
  pos_margin: 0.1
  neg_margin: 10.0
  pos_weight: 1.0
  neg_obj_weight: 0.6
  neg_scene_weight: 0.4
  negatives: within
  scene_candidates: 10000
augment:
  resample: true
  color_jitter: true
  random_erasing: true
model:
  net:
    arch: MinkUNet34
  shared_weights: false
  normalize_features: false
optim:
  optimizer: adamw
  lr: 1.0e-3
  lr_min: 1.0e-4
  weight_decay: 1.0e-4
  schedule: cosine
  amp: true                  # bf16 on CUDA
log:
  log_every: 50
  val_every: 1000
  val_pairs: 64
  checkpoint_every: 1000
