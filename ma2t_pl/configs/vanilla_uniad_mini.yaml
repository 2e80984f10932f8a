# Vanilla (clean) training of UniAD-mini from scratch on the embedded synthetic nuScenes data.
#   ma2t fit --config configs/vanilla_uniad_mini.yaml
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 4
  precision: 32-true
  log_every_n_steps: 25
  gradient_clip_val: 5.0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: vanilla_uniad_mini
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # best by val planning L2
      init_args:
        monitor: val/plan_l2_at_avg
        mode: min
        filename: best-{epoch:02d}
        dirpath: runs/vanilla_uniad_mini/checkpoints
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt: the latest epoch
      init_args:
        monitor: null
        save_top_k: 1
        filename: last
        enable_version_counter: false
        dirpath: runs/vanilla_uniad_mini/checkpoints
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  model:
    class_path: ma2t_pl.models.UniADMini
  lr: 0.002
  weight_decay: 0.01
  warmup_steps: 100
data:
  dataroot: null          # null: generate the synthetic dataroot into the cache on first use
  version: v1.0-trainval
  batch_size: 4
  num_workers: 2
