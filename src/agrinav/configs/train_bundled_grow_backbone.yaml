# Eighth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 8"): does the small model lack
# capacity where its features are made? Stage 7 grew the head (+0.6 points on 1,000 test images). Here the
# bundled weights are grown by one ResNet basic block (two 3x3 convs + BN, a skip) at the end of
# backbone stages 3 and 4 (64 and 128 channels: the features behind P3 and P4, where the small and
# medium plants are found), each starting as the identity, so the grown model begins with exactly the
# bundled model's outputs; then stage 7's recipe and images (seeds 11-14, which the bundled weights
# never saw), so that only the place of the added capacity differs. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_grow_backbone.yaml --out runs/bundled_grow_backbone
# 3 epochs, 116 min on the 2-core AMD EPYC dev machine. Tried and not adopted (docs/MODEL_CARD.md: test
# AP50 0.776 -> 0.785 every box on synthetic:999:1000, at 30.6 instead of 43.0 onnxruntime FPS); kept so
# that the result can be reproduced.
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
    backbone_residual_blocks: [0, 0, 1, 1, 0]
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
