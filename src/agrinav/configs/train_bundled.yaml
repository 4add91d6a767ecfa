# The bundled detector (src/agrinav/weights/bundled.pt), trained on the 2-core CPU dev machine:
#   agrinav train --config src/agrinav/configs/train_bundled.yaml --out runs/bundled
# then copy runs/bundled/model.pt to src/agrinav/weights/bundled.pt (docs/MODEL_CARD.md).
# Data: synthetic paddy images (seed 0) + the CWFID train split ($AGRINAV_DATA_DIR/cwfid, image 28 kept
# in test only); 10 % of each held out for validation (best epoch by val AP50).
# Model: a slim lightweight_ds (dense 3x3 backbone, 1/2/2/2/1 convs per stage, 64-channel FPN, 2 separable
# conv head with BatchNorm) at 512 x 512, so that onnxruntime runs it at >= 30 FPS on this CPU.
# 28 epochs took 114 min on the 2-core dev machine (two threads, NHWC convolutions).
recipe: bundled
model:
  name: lightweight_ds
  input_size: 512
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
  train: ["synthetic:0:3000", "cwfid:${AGRINAV_DATA_DIR}/cwfid:train"]
  train_weights: [1.0, 16.0]     # a CWFID image is drawn 16x as often as a synthetic one (~19 % of draws)
  cache_max_side: 768            # decode CWFID's 1296 x 966 PNGs once, keep them at 768 px
  val_fraction: 0.1
  weed_oversample: 5.0
  augment_params: {hue: 0.0}     # torchvision's hue jitter costs ~0.1-0.8 s per image on this CPU
optim:
  name: adam
  lr: 0.001
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: cosine
  min_lr: 0.00001
  warmup_iters: 100
early_stop:
  patience: 0
eval:
  every: 3
  select: val_map50
epochs: 28
batch_size: 8
seed: 0
threads: 2   # both cores (an otherwise idle machine; with other work on them, 1 thread is faster)
