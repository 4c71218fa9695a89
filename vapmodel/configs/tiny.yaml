# A randomly initialised tiny TalkNet and a one-layer inter-speaker stage, 4 s of context
# and a 1 s stride: about a minute per epoch of the `vapdata demo` corpus on a CPU.
# For tests, the synthetic corpus and the README quick start, not for results.
backbone:
  name: talknet
  options: {size: tiny}
model:
  dim: 32
  layers: 1
  heads: 2
  dropout: 0.0
  context_limit_s: 4.0
  causal: true
  modality: av
  finetune: full  # nothing pretrained to adapt
loss:
  mu: 0.1
data:
  context_s: 4.0
  stride_s: 1.0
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
