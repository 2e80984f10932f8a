# MA2T (module-wise noise injection + DWAA) of UniAD-mini, fine-tuned from the vanilla checkpoint.
#   ma2t fit --config configs/vanilla_uniad_mini.yaml      # first, once: the vanilla model
#   ma2t fit --config configs/ma2t_uniad_mini.yaml
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 1
  precision: 32-true
  log_every_n_steps: 25
  gradient_clip_val: 5.0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: ma2t_uniad_mini
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # best by val planning L2
      init_args:
        monitor: val/plan_l2_at_avg
        mode: min
        filename: best-{epoch:02d}
        dirpath: runs/ma2t_uniad_mini/checkpoints
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # last.ckpt: the latest epoch
      init_args:
        monitor: null
        save_top_k: 1
        filename: last
        enable_version_counter: false
        dirpath: runs/ma2t_uniad_mini/checkpoints
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: callbacks.DWAA
      init_args:
        interval: 100
        r: 0.2
        rule: paper           # paper | reference (the public code's softmax rule)
        enabled: true
model:
  model:
    class_path: ma2t_pl.models.UniADMini
  init_checkpoint: runs/vanilla_uniad_mini/checkpoints/last.ckpt
  lr: 0.0005
  weight_decay: 0.01
  warmup_steps: 20
  clean_loss_weight: 0.0
  adversary:
    points:
      img: {norm: linf, eps: 0.031373}       # 8/255 in [0, 1] pixels (public code)
      track_motion: {norm: linf, eps: 0.1}
      map_motion: {norm: linf, eps: 0.1}
      motion_occ: {norm: linf, eps: 0.1}
      motion_plan: {norm: linf, eps: 0.1}
    steps: 5
    random_start: true
    objective: total        # total | sub_loss | plan
    bn_mode: eval
data:
  dataroot: null
  version: v1.0-trainval
  batch_size: 4
  num_workers: 2
