# Fifth stage of the bundled detector (docs/MODEL_CARD.md): a warm restart of the fourth stage
# (train_bundled_ft4.yaml -> runs/bundled_ft4, = src/agrinav/weights/bundled.pt: copy it there to rerun
# this without stage 4) on 12,000 synthetic images
# no earlier stage saw (seeds 7-10), otherwise stage 4's recipe, run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft5.yaml --out runs/bundled_ft5
# Why: stage 4's gain came from fresh images alone; this asks whether another such restart still pays.
# 3 epochs, 56 min on the 2-core AMD EPYC dev machine. Tried and not adopted (docs/MODEL_CARD.md: test
# AP50 0.761 -> 0.759); kept so that the result can be reproduced.
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_ft4/model.pt   # the stage-4 output (the bundled weights before this stage)
  options:
    channels: [16, 32, 64, 128, 256]
    convs_per_stage: [1, 2, 2, 2, 1]
    separable: false
    fpn_channels: 64
    head_channels: 64
    head_convs: 2
    head_norm: bn
    head_separable: true
    anchor_base_scale: 3.0
data:
  train: ["synthetic:7:3000", "synthetic:8:3000", "synthetic:9:3000", "synthetic:10:3000",
          "cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  train_weights: [1.0, 1.0, 1.0, 1.0, 32.0]   # CWFID keeps about a fifth of the draws, as in stage 2
  cache_max_side: 768
  val_fraction: 0.1
  weed_oversample: 5.0
  augment_params: {hue: 0.0}
optim:
  name: adam
  lr: 0.0004
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: cosine
  min_lr: 0.00001
  warmup_iters: 100
early_stop:
  patience: 0
eval:
  every: 1
  select: val_map50
epochs: 3
batch_size: 8
seed: 0
threads: 2
