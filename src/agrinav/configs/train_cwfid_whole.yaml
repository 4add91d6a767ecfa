# Fine-tuning the bundled detector on the CWFID training images, whole frames (the control of
# train_cwfid_tiles.yaml; docs/DETECTION.md, "Large images: tiles"). Each 1296 x 966 photo is resized to
# the 512-px input, so its plants shrink 2.5 times. Run as
#   agrinav train --config train_cwfid_whole --out runs/cwfid_whole
# and compare with
#   agrinav eval --model runs/cwfid_whole/model.pt --dataset cwfid::test --out runs/eval_cwfid_whole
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
  train: ["cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  cache_max_side: 1296     # the photos at full size: the tiles recipe cuts them from the same pixels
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
  every: 4
  select: val_map50
epochs: 40                 # 35 photos x 40 = 1,400 draws, as the tiles recipe's 140 tiles x 10
batch_size: 8
seed: 0
threads: 2
