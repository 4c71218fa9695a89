# A randomly initialised tiny TalkNet and a one-layer inter-speaker stage: seconds per epoch
# on a CPU. For tests, the synthetic corpus and the README quick start, not for results.
backbone:
  name: talknet
  options: {size: tiny}
model:
  dim: 32
  layers: 1
  heads: 2
  dropout: 0.0
  context_limit_s: 10.0
  causal: true
  modality: av
  finetune: full  # nothing pretrained to adapt
loss:
  mu: 0.1
data:
  batch_size: 4
  num_workers: 0
  shuffle_buffer: 64
train:
  epochs: 2
  lr: 1.0e-3
  warmup_frac: 0.0
  patience: 2
eval:
  step_s: 1.0
  batch_size: 8
