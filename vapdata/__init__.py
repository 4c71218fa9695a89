"""vapdata: build multimodal turn-taking datasets from dyadic corpora (NoXi, NoXi+J, EDR)."""

__version__ = "0.1.0"
