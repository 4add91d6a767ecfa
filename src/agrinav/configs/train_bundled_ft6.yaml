# Sixth stage of the bundled detector (docs/MODEL_CARD.md): the stage-4 weights (runs/bundled_ft4 =
# src/agrinav/weights/bundled.pt: copy it there to rerun this) fine-tuned at a larger input, 576 px
# instead of 512, on 6,000 synthetic images no stage saw (seeds 11-12) + CWFID, run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft6.yaml --out runs/bundled_ft6
# Why: small plants are the largest loss (MODEL_CARD.md, by object size) and more images at 512 no
# longer paid (stage 5); evaluating stage 4 at 576 without training helped the small plants a little
# but hurt the rest. 2 epochs, Adam 2e-4 cosine; 21 min on the 2-core AMD EPYC machine. Tried and not
# adopted (docs/MODEL_CARD.md: every-box AP50 0.761 -> 0.753; small plants +1.1, large -13 points).
recipe: bundled
model:
  name: lightweight_ds
  input_size: 576
  init: runs/bundled_ft4/model.pt   # the stage-4 output (the bundled weights before this stage)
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
  train: ["synthetic:11:3000", "synthetic:12:3000",
          "cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  train_weights: [1.0, 1.0, 16.0]   # CWFID keeps its share of the draws, as in stages 2-5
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
