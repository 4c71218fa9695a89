"""Pretrained audio-visual backbones behind one interface (see base.Backbone)."""
