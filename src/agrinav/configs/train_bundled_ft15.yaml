# Fifteenth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 15"): stage 14 (the shipped
# `bundled` of the thirteenth session, run path runs/bundled_ft14/model.pt; in git:
# `git show 0e2b23c:src/agrinav/weights/bundled.pt`) trained 2 more epochs on 8,000 images no stage saw
# (seeds 19-22) with stage 14's recipe plus an exponential moving average of the weights (ema.decay
# 0.998: it averages over about 500 of the run's 1,810 steps). model.pt is the average, model_trained.pt
# the same run without it. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft15.yaml --out runs/bundled_ft15
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_ft14/model.pt   # stage 14 (above)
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
  train: ["synthetic:19:2000", "synthetic:20:2000", "synthetic:21:2000", "synthetic:22:2000",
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
ema:
  decay: 0.998
early_stop:
  patience: 0
eval:
  every: 1
  select: val_map50
epochs: 2
batch_size: 8
seed: 0
threads: 2
