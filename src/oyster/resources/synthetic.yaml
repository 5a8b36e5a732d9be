# The default experiment: the built-in synthetic LiDAR world (no download needed).
# 8 logs x 50 frames (10 Hz, 5 s each); logs 000-005 train, 006-007 validate.
seed_everything: 0
data:
  class_path: oyster.data.OysterDataModule
  init_args:
    source:
      name: synthetic
      root: null
      options:
        num_logs: 8
        frames_per_log: 50
        seed: 0
        # Ray-cast frames are kept on disk (about 600 MB for these 400 frames) and read back:
        # training reads every frame 5 times per epoch (sweep stacking), and simulating a frame
        # costs about 60 ms, which made the data pipeline 2.5x slower than the training step.
        cache_dir: runs/synthetic_cache
    splits:
      train: [synth-000, synth-001, synth-002, synth-003, synth-004, synth-005]
      val: [synth-006, synth-007]
    # CPU-sized voxels: 0.3125 m -> 256 x 256 over the full range (the paper: 0.15625 m, 512 x 512).
    grid:
      region: {x_min: 0.0, x_max: 80.0, y_min: -40.0, y_max: 40.0}
      bev_step: 0.3125
# A CPU-sized detector (~0.3 M parameters; the paper's is 2.5 M): one batch of 4 full-range frames
# trains in about a second on one core. Train on a label store (e.g. the DBSCAN seed labels):
#   oyster fit --config configs/synthetic.yaml --data.init_args.labels runs/synthetic/round_0
model:
  class_path: oyster.models.DetectorModule
  init_args:
    network:
      stem_channels: 32
      stem_layers: 1
      stage_blocks: [2, 2, 2]
      stage_widths: [16, 24, 32]
      fpn_channels: 64
      cls_channels: 32
      reg_channels: 64
      head_layers: 2
    lr: 0.004
    weight_decay: 0.0001
    # NHWC layout: on a CPU with the sparse first convolution a training step takes ~0.88 of the
    # time (no layout copies around oneDNN's convolutions); the same numbers up to rounding.
    channels_last: true
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 10
  log_every_n_steps: 10
  default_root_dir: runs/synthetic
