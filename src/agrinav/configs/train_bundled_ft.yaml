# Second stage of the bundled detector (src/agrinav/weights/bundled.pt): a warm restart of the first
# stage (train_bundled.yaml -> runs/bundled) on twice the synthetic data (seed 1 added), run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft.yaml --out runs/bundled_ft
# then copy runs/bundled_ft/model.pt to src/agrinav/weights/bundled.pt (docs/MODEL_CARD.md).
# Why: in the first stage the validation AP50 still rose while the learning rate was high and the
# train/val loss gap (0.41 / 0.53) says more data helps; a restart with fresh images costs less than
# a new run from scratch on this CPU.
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled/model.pt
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
  train: ["synthetic:0:3000", "synthetic:1:3000", "cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  train_weights: [1.0, 1.0, 16.0]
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
  every: 2
  select: val_map50
epochs: 10
batch_size: 8
seed: 0
threads: 2
