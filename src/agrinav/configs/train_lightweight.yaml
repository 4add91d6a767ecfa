# Lightweight CNN-FPN recipe (spec section "Lightweight CNN-FPN: Training", Table "Lightweight Model
# Training Hyperparameters"): Adam lr 5e-4, cosine annealing, weight decay 1e-4, gradient clip 1.0,
# 12 epochs, batch 4 on CPU / 16 on GPU, input 192 x 192 on CPU / 512 x 512 on GPU, weed-containing
# images oversampled 5x, class-weighted BCE (rice 1, weed 3) + SmoothL1 (the model's defaults).
recipe: lightweight
model:
  name: lightweight
  input_size: 192
  input_size_gpu: 512
data:
  train: ["synthetic:0:800"]
  val: ["synthetic:1:100"]
  weed_oversample: 5.0
optim:
  name: adam
  lr: 0.0005
  weight_decay: 0.0001
  clip_norm: 1.0
schedule:
  name: cosine
early_stop:
  patience: 0
epochs: 12
batch_size: 4
batch_size_gpu: 16
seed: 0
