"""vapmodel: train and evaluate Multimodal Voice Activity Projection (MM-VAP) models."""

from vapdata import __version__

__all__ = ["__version__"]
