# Sixteenth stage of the bundled detectors (docs/MODEL_CARD.md, "Stage 16"): stage 15's recipe (two
# epochs on seeds 19-22 with an exponential moving average of the weights, ema.decay 0.998) applied to
# stage 13, the `bundled-accurate` of the thirteenth session (run path runs/bundled_accurate/model.pt; in
# git: `git show 0e2b23c:src/agrinav/weights/bundled_accurate.pt`). model.pt is the average,
# model_trained.pt the same run without it. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_accurate16.yaml --out runs/bundled_accurate16
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
  init: runs/bundled_accurate/model.pt   # stage 13 (above)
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
