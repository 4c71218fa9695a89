# MM-VAP with the Whisper-Flamingo (Whisper small + AV-HuBERT) backbone; LoRA r 32, alpha 64.
# AV-HuBERT weights carry a non-commercial licence.
backbone:
  name: whisper_flamingo
  # Whisper small + AV-HuBERT large; pass the checkpoints with --set backbone.options.KEY=PATH
  options: {whisper_size: small, whisper_checkpoint: null, avhubert_checkpoint: null, flamingo_checkpoint: null}
model:
  dim: 256
  layers: 3
  heads: 4
  dropout: 0.1
  context_limit_s: 10.0
  causal: true
  finetune: lora
  lora_r: 32
  lora_alpha: 64
loss:
  mu: 0.1
data:
  batch_size: 4
  num_workers: 4
  shuffle_buffer: 512
train:
  epochs: 8
  lr: 1.0e-4
  precision: auto
eval:
  step_s: 0.5
