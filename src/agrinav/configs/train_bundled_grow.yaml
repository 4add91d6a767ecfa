# Seventh stage of the bundled detector (docs/MODEL_CARD.md, "Stage 7"): does the small model lack
# capacity? The bundled weights grown by one inverted-residual block per head branch (1x1 64->256,
# 3x3 depthwise, 1x1 256->64, skip; +72,448 parameters), each block starting as the identity, so the
# grown model begins with exactly the bundled model's outputs; then a warm restart on 12,000 synthetic
# images the bundled weights never saw (seeds 11-14; stage 6, not adopted, used 11-12), otherwise
# stage 4's recipe. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_grow.yaml --out runs/bundled_grow
# 3 epochs, 110 min on the 2-core AMD EPYC dev machine. Not adopted when it ran (docs/MODEL_CARD.md: test
# AP50 0.761 -> 0.760 every box, under the head's blended BatchNorm statistics); with per-level head
# norms calibrated (`agrinav calibrate --level-norms`) it scores 0.841: stage 12.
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
    head_residual_blocks: 1
    head_residual_expansion: 4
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
epochs: 3
batch_size: 8
seed: 0
threads: 2
