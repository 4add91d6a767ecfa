# Tenth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 10"): are the smallest plants missed
# because the finest pyramid level is too coarse? Boxes under 16 px a side (256-px image) are 11 % of
# all boxes and are found 3-42 % of the time; the finest anchors (P3, stride 8) are 24-38 px at the
# 512-px input, i.e. 12-19 px in the image. Here the bundled weights are grown by a P2 level (stride 4,
# from backbone stage 2; a new 1x1 lateral and a depthwise-separable 3x3 output conv, +7,040
# parameters) with anchors of 12-19 px at the input (6-9.5 px in the image), read by the same shared
# head; then stage 7's images (seeds 11-14, which the bundled weights never saw) and recipe, for one
# epoch instead of three (a P2 training step costs about 3x the bundled model's on this CPU). Run as
#   agrinav train --config src/agrinav/configs/train_bundled_p2.yaml --out runs/bundled_p2
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_ft4/model.pt   # the stage-4 output (the bundled weights when this stage ran: `git show 1af5fc0:src/agrinav/weights/bundled.pt`)
  options:
    channels: [16, 32, 64, 128, 256]
    convs_per_stage: [1, 2, 2, 2, 1]
    separable: false
    fpn_channels: 64
    head_channels: 64
    head_convs: 2
    head_norm: bn
    head_separable: true
    p2_level: true
    anchor_base_scale: 3.0
data:
  train: ["synthetic:11:3000", "synthetic:12:3000", "synthetic:13:3000", "synthetic:14:3000",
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
epochs: 1
batch_size: 8
seed: 0
threads: 2
