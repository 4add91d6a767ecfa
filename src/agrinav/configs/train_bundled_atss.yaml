# Ninth stage of the bundled detector (docs/MODEL_CARD.md, "Stage 9"): does the assignment of anchors
# hold the small plants back? The bundled weights (stage 4) trained on with ATSS assignment
# (`assigner: atss`: each box's positives are its nearest anchors, 9 positions per level, whose IoU
# reaches the mean plus the standard deviation of those candidates' IoUs; docs/MODELS.md) in place of
# the IoU thresholds 0.5 / 0.4, which give a plant under 16 px only its best anchor(s). Otherwise
# exactly stage 5 (same images, seeds 7-10, same recipe), so that the assignment is the only
# difference from a run already measured. Run as
#   agrinav train --config src/agrinav/configs/train_bundled_atss.yaml --out runs/bundled_atss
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
    anchor_base_scale: 3.0
    assigner: atss   # the one change from stage 5 (default: iou, thresholds 0.5 / 0.4)
data:
  train: ["synthetic:7:3000", "synthetic:8:3000", "synthetic:9:3000", "synthetic:10:3000",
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
