# The paper's baseline, "a frozen version of the original CPC + 3DResNet": pretrained CPC
# and r3d_18 encoders frozen, the layers we add around them and MM-VAP's own layers
# trained; non-causal, 8 epochs, a linear schedule from lr 0.009, 10 s context, 0.5 s
# stride, mu 0.1. Values marked "ours" are not in the paper (docs/training.md).
backbone:
  name: cpc_resnet
  options: {cpc_checkpoint: null, r3d_checkpoint: null}
model:
  dim: 256             # ours
  layers: 3            # ours
  heads: 4             # ours
  dropout: 0.1         # ours
  context_limit_s: 10.0  # = the 10 s context
  causal: false        # paper: non-causal
  modality: av
  finetune: frozen     # paper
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
  patience: 8          # ours
  val_events: false    # ours: non-causal event scoring costs one window per frame; `vapmodel evaluate` scores them
eval:
  step_s: 0.5          # ours (causal models only)
  lookahead_s: 0.5     # ours
