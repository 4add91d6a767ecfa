# Baseline recipe (spec: "a baseline torchvision retinanet_resnet50_fpn was trained first as a sanity
# check on the data pipeline"): SGD lr 0.001, momentum 0.9, weight decay 1e-4, batch 2, StepLR x0.1
# after epoch 9, gradient clip 1.0, 12 epochs, the WeedDet data pipeline (600 x 1000).
# No pretrained weights (weights=None, weights_backbone=None): nothing is downloaded.
recipe: baseline
model:
  name: retinanet
  input_size: [600, 1000]   # h, w
data:
  train: ["synthetic:0:800"]
  val: ["synthetic:1:100"]
  weed_oversample: 1.0   # off: the spec oversamples weed images 5x for the lightweight model only, not for the baseline
optim:
  name: sgd
  lr: 0.001
  momentum: 0.9
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: step
  step_epochs: [9]
  gamma: 0.1
early_stop:
  patience: 0
epochs: 12
batch_size: 2
seed: 0
