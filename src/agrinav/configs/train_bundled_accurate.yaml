# Thirteenth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 13"): does training with per-level
# head BatchNorm add to what calibrating it afterwards gave (stages 11 and 12)? Every stage before
# was validated, and its best epoch chosen, under one blended running statistic per head norm; here each
# pyramid level keeps its own running statistics and its own scale and shift while training, so the
# validation AP50 that picks the epoch is the AP50 the shipped model has. It starts from stage 12,
# stage 7 calibrated (the head-grown model, `agrinav calibrate --level-norms`, written to runs/recal_grow.pt:
#   agrinav train --config src/agrinav/configs/train_bundled_grow.yaml --out runs/bundled_grow
#   agrinav calibrate --model runs/bundled_grow/model.pt --level-norms --data synthetic:11:256 \
#       --data cwfid::train --images 300 --out runs/recal_grow.pt
# ), then trains on 8,000 synthetic images no earlier stage saw (seeds 15-18) with stage 7's recipe at
# half its learning rate, for two epochs. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_accurate.yaml --out runs/bundled_accurate
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/recal_grow.pt   # stage 7 calibrated (above); its per-level norms load one to one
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
    head_residual_blocks: 1
    head_residual_expansion: 4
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
