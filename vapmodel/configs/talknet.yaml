# The paper's MM-VAP with the TalkNet-ASD backbone (the default config of `vapmodel train`).
# LoRA r = alpha = 16 on the backbone; inter-speaker attention and heads trained in full.
backbone:
  name: talknet
  # pretrain_TalkSet.model of TaoRuijie/TalkNet-ASD; without it the backbone is random
  # (set it with --set backbone.options.checkpoint=PATH)
  options: {checkpoint: null}
model:
  dim: 256
  layers: 3
  heads: 4
  dropout: 0.1
  context_limit_s: 10.0
  causal: true
  modality: av
  finetune: lora
  lora_r: 16
  lora_alpha: 16
loss:
  mu: 0.1
  semantic: true
data:
  frame_hz: 25
  context_s: 10.0
  future_s: 2.0
  stride_s: 0.5
  batch_size: 8
  num_workers: 4
  shuffle_buffer: 512
  swap_prob: 0.5
train:
  epochs: 8
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_frac: 0.05
  grad_clip: 1.0
  patience: 3
  precision: auto
eval:
  step_s: 0.5
  batch_size: 16
