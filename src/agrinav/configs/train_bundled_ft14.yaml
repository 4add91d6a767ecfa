# Fourteenth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 14"): stage 13's training with
# per-level head BatchNorm, applied to the default (fast) model. It starts from stage 11 (the stage-4
# weights with per-level norms calibrated:
#   agrinav calibrate --model runs/bundled_ft4/model.pt --level-norms --data synthetic:3:256 \
#       --data cwfid::train --images 300 --out runs/bundled_levelbn.pt
# ) and trains on stage 13's images (seeds 15-18, 8,000 images no earlier stage of this model saw) with
# stage 13's recipe, so that only the starting model differs. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft14.yaml --out runs/bundled_ft14
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_levelbn.pt   # stage 11 (above); its per-level norms load one to one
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
  train: ["synthetic:15:2000", "synthetic:16:2000", "synthetic:17:2000", "synthetic:18:2000",
          "cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  train_weights: [1.0, 1.0, 1.0, 1.0, 32.0]   # CWFID keeps about a fifth of the draws, as in stage 2
  cache_max_side: 768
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
  warmup_iters: 100
early_stop:
  patience: 0
eval:
  every: 1
  select: val_map50
epochs: 2
batch_size: 8
seed: 0
threads: 2
