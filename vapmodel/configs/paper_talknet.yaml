# The paper's MM-VAP with TalkNet-ASD, as the paper states it: non-causal, 8 epochs, a
# linear schedule from lr 0.009, LoRA r = alpha = 16, 10 s context, 0.5 s stride, mu 0.1.
# Values the paper does not state are ours (marked "ours"); docs/training.md traces each one.
backbone:
  name: talknet
  options: {checkpoint: null}  # pretrain_TalkSet.model of TaoRuijie/TalkNet-ASD
model:
  dim: 256             # ours
  layers: 3            # ours
  heads: 4             # ours
  dropout: 0.1         # ours
  context_limit_s: 10.0  # = the 10 s context
  causal: false        # paper: non-causal
  modality: av
  finetune: lora       # paper
  lora_r: 16           # paper
  lora_alpha: 16       # paper
loss:
  mu: 0.1              # paper
  semantic: true       # paper
data:
  context_s: 10.0      # paper
  stride_s: 0.5        # paper
  batch_size: 8        # ours
  num_workers: 4       # ours
  shuffle_buffer: 512  # ours
train:
  epochs: 8            # paper
  lr: 0.009            # paper
  warmup_frac: 0.0     # paper: linear schedule from 0.009 (no warm-up)
  patience: 8          # ours: no early stop before the paper's 8 epochs
  val_events: false    # ours: non-causal event scoring costs one window per frame; `vapmodel evaluate` scores them
eval:
  step_s: 0.5          # ours (causal models only)
  lookahead_s: 0.5     # ours: every frame sees 0.5 s of future
