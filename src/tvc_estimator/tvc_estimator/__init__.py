"""Estimation experiments, model report and diagnosis for the TVC EMA rig."""

__version__ = "0.1.0"
