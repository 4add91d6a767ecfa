# Fine-tuning the bundled detector on the CWFID training images cut into 2 x 2 overlapping tiles
# (tiles:2x2:...; docs/DETECTION.md, "Large images: tiles"): each 720 x 537 tile is resized to the 512-px
# input, so its plants shrink 1.4 times instead of the whole frame's 2.5. The tiles of one photo stay on
# one side of the validation split. The same recipe as train_cwfid_whole.yaml (its control) but for the
# data (its cut pieces ignored: data.ignore_difficult), the epochs (the same number of draws) and
# eval.every (ten validations each). Run as
#   agrinav train --config train_cwfid_tiles --out runs/cwfid_tiles
# and compare with
#   agrinav eval --model runs/cwfid_tiles/model.pt --dataset cwfid::test --tiles 2x2 --out runs/eval_cwfid_tiles
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: bundled
  options:
    channels: [16, 32, 64, 128, 256]
    convs_per_stage: [1, 2, 2, 2, 1]
    separable: false
    fpn_channels: 64
    head_channels: 64
    head_convs: 2
    head_norm: bn
    head_level_norms: true
    head_separable: true
    anchor_base_scale: 3.0
data:
  train: ["tiles:2x2:cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  cache_max_side: 1296     # the tiles at full size
  ignore_difficult: true   # a box cut to less than half by a tile edge is difficult: neither positive nor negative
  val_fraction: 0.1
  weed_oversample: 5.0
  augment_params: {hue: 0.0}
optim:
  name: adam
  lr: 0.0002
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: cosine
  min_lr: 0.00001
  warmup_iters: 20
early_stop:
  patience: 0
eval:
  every: 1
  select: val_map50
epochs: 10                 # 140 tiles x 10 = 1,400 draws, as the whole-frame recipe's 35 photos x 40
batch_size: 8
seed: 0
threads: 2
