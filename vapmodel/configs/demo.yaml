# The demo model that has learned: the tiny TalkNet trained long enough on the synthetic
# corpus (`vapdata demo --sessions 20 --minutes 2`) to follow its turn-taking cues
# (docs/live.md#a-demo-model-that-has-learned). 4 epochs x 75 steps of batch 4 (300 steps,
# 1200 windows of 4 s at a 2 s stride), lr 2e-3: the budget of tools/exp_modalities.py,
# at which the audio-visual model beats audio-only on shift/hold. Trained from scratch, so
# its BatchNorms learn batch statistics (batchnorm: batch; training passes are then not
# strictly causal, inference is; every report and the model card say so,
# docs/backbones.md#causal-mode-all-backbones). For the live page and trying the toolkit
# out, not for results.
backbone:
  name: talknet
  options: {size: tiny, batchnorm: batch}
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
  stride_s: 2.0
  batch_size: 4
  num_workers: 0
  shuffle_buffer: 64
train:
  epochs: 4
  max_steps_per_epoch: 75
  lr: 2.0e-3
  warmup_frac: 0.0
  patience: 4
  val_events: false
eval:
  step_s: 1.0
  batch_size: 8
