# WeedDet recipe (spec section "WeedDet: Training Configuration and Results"):
# SGD lr 0.01, momentum 0.9, weight decay 1e-4, batch 2, gradient clip 1.0, cosine schedule with
# warm restarts, images resized to 600 x 1000, augmentation (flip, shift, brightness, blur, CLAHE),
# stop when validation loss diverges. The spec trained 94 epochs over several Colab sessions (--resume).
# Ours, not the spec's: 500 iterations of linear warm-up (SGD at 0.01 from random init otherwise
# diverges in the first steps), restart cycle 10 epochs doubling (10, 30, 70), early-stop patience 5.
# Train on your own data:  --set "data.train=[voc:/data/rice/train]" --set "data.val=[voc:/data/rice/val]"
recipe: weeddet
model:
  name: weeddet
  input_size: [600, 1000]   # h, w
data:
  train: ["synthetic:0:800"]
  val: ["synthetic:1:100"]
  weed_oversample: 1.0   # off: the spec oversamples weed images 5x for the lightweight model only, not for WeedDet
  augment: true
optim:
  name: sgd
  lr: 0.01
  momentum: 0.9
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: cosine_restarts
  restart_epochs: 10
  restart_mult: 2
  min_lr: 0.0
  warmup_iters: 500
early_stop:
  patience: 5
eval:
  select: val_map50
epochs: 94
batch_size: 2
seed: 0
