"""Names of the backbones `build_backbone` knows, in a torch-free module so CLI help stays fast."""

from __future__ import annotations

BACKBONES = ("talknet", "whisper_flamingo", "cpc_resnet")
