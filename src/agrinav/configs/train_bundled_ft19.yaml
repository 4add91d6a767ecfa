# Nineteenth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 19"): does a teacher help where
# more data stopped paying? Stage 15's run (stage 14 = the shipped `bundled` trained 2 more epochs on
# seeds 19-22, same recipe, seed and validation split) with one change: dense knowledge distillation
# from `bundled-accurate` (stage 13, AP50 0.845 against 0.833) on the same anchors (distill.*,
# models/distill.py), and without stage 15's moving average, so that it compares with stage 15's
# trained weights (model_trained.pt). The run in MODEL_CARD.md named the two by the files they were then,
# init `bundled` and teacher `bundled-accurate` (in git: `git show 2b9bdc2:src/agrinav/weights/bundled.pt`
# and `git show 39adc7f:src/agrinav/weights/bundled_accurate.pt`). Run as
#   agrinav train --config src/agrinav/configs/train_bundled_ft19.yaml --out runs/bundled_ft19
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
distill:
  teacher: runs/bundled_accurate/model.pt   # stage 13 (above)
  weight: 1.0
early_stop:
  patience: 0
eval:
  every: 1
  select: val_map50
epochs: 2
batch_size: 8
seed: 0
threads: 2
