"""Readers and writers for the annotation formats found in dyadic corpora.

- :mod:`vapdata.annotations.nova`: NOVA ``.annotation`` + ``.annotation~`` (ASCII/BINARY).
- :mod:`vapdata.annotations.csv`: NOVA CSV exports and MultiMediate ``*.annotation.csv``.
- :mod:`vapdata.annotations.vadtxt`: layout C ``vad_<role>.txt`` segment lists.
- :mod:`vapdata.annotations.validate`: the time rule all of them apply and their one
  error class, ``AnnotationFormatError`` (file and row or byte in the message).
"""
