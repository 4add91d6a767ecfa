# A third stage for the bundled detector, TRIED AND NOT ADOPTED (docs/MODEL_CARD.md, "Stage 3"): a warm
# restart of the second stage (train_bundled_ft.yaml's output, the bundled weights) on fresh synthetic
# images (seed 2 instead of seed 0, which the first two stages saw 38 epochs), lr 3e-4, with the
# generator's difficult boxes ignored in the loss, run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft3.yaml --out runs/bundled_ft3
# 9 epochs, about 77 min on the 2-core dev machine (74 min of epochs). On synthetic:999:200 its AP50 was lower than stage 2's
# (0.717 against 0.726 counting every box; 0.762 against 0.769 with difficult boxes ignored) although
# AP@[.5:.95] rose (0.413 against 0.404), so the bundled weights stay stage 2's.
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_ft/model.pt   # the stage-2 output (train_bundled_ft.yaml)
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
  train: ["synthetic:2:3000", "synthetic:1:3000", "cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  train_weights: [1.0, 1.0, 16.0]
  cache_max_side: 768
  val_fraction: 0.1
  weed_oversample: 5.0
  augment_params: {hue: 0.0}
  ignore_difficult: true   # what this run did (not the default)
optim:
  name: adam
  lr: 0.0003
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: cosine
  min_lr: 0.00001
  warmup_iters: 100
early_stop:
  patience: 0
eval:
  every: 3
  select: val_map50
epochs: 9
batch_size: 8
seed: 0
threads: 2
