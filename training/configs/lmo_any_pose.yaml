# Fine-tuning leg for any pose (issue 32): production's networks on frames with free rotations,
# heaps and bins, two cameras and a warm-to-neutral white balance (synth_train_any*.json), every
# scene crop rolled about its line of sight and half the object inputs turned at random.
# Paths and init_from are set on the command line (docs/training.md, "Any pose").
name: lmo_any_pose
seed: 8
batch_size: 4
max_steps: 3600
data:
  train_dir: [runs/samples_train_any_a, runs/samples_train_any_b, runs/samples_train_any_c]
  val_dir: runs/samples_calib_free
  voxel_mm: 5.0
  scene_points: 20000
  object_points: 2048
  use_rgb: true
  crop: true
  crop_factor: 0.75
  num_workers: 0
mining:
  tau_p_mm: 6.0
  max_positives: 1000
  safety: object
  t_scale: 0.1
loss:
  kind: infonce
  temperature: 0.1
  infonce_scene_negatives: 1024
augment:
  crop_jitter: 0.3
  view_roll_deg: 180.0
  object_rotation_prob: 0.5
model:
  net:
    arch: MinkUNet14-small
  shared_weights: false
  normalize_features: true
optim:
  optimizer: adamw
  lr: 1.0e-4
  lr_min: 1.0e-5
  weight_decay: 1.0e-4
  schedule: cosine
  warmup_steps: 20
  grad_clip_norm: 5.0
log:
  log_every: 20
  val_every: 200
  val_pairs: 16
  checkpoint_every: 200
