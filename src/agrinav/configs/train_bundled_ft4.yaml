# Fourth and last stage of the bundled detector (src/agrinav/weights/bundled.pt; docs/MODEL_CARD.md): a
# warm restart of the second stage (train_bundled_ft.yaml -> runs/bundled_ft) on 12,000 synthetic images
# no earlier stage saw (seeds 3-6), every box learnt as in stage 2 (difficult boxes not ignored),
# lr 4e-4 as in stage 2, run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft4.yaml --out runs/bundled_ft4
# then copy runs/bundled_ft4/model.pt to src/agrinav/weights/bundled.pt.
# Why: stage 2's gain came with fresh images; stage 3 (train_bundled_ft3.yaml) changed two things at
# once (fresh images and ignored difficult boxes) and lost. This run keeps stage 2's loss and only
# brings new images. 5 epochs, about 95 min on the 2-core dev machine.
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_ft/model.pt   # the stage-2 output (the bundled weights before this stage)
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
  train: ["synthetic:3:3000", "synthetic:4:3000", "synthetic:5:3000", "synthetic:6:3000",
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
epochs: 5
batch_size: 8
seed: 0
threads: 2
