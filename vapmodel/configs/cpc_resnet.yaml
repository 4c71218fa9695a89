# The CPC (audio) + 3D-ResNet-18 (video) baseline; pretrained encoders kept frozen, as VAP
# keeps its CPC encoder frozen.
backbone:
  name: cpc_resnet
  # VAP's CPC checkpoint and torchvision's r3d_18 Kinetics weights
  options: {cpc_checkpoint: null, r3d_checkpoint: null}
model:
  dim: 256
  layers: 3
  heads: 4
  dropout: 0.1
  context_limit_s: 10.0
  causal: true
  finetune: frozen
loss:
  mu: 0.1
data:
  batch_size: 8
  num_workers: 4
  shuffle_buffer: 512
train:
  epochs: 8
  lr: 1.0e-4
eval:
  step_s: 0.5
