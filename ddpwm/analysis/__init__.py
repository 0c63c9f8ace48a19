"""Analyses of observation models and world models (``python -m ddpwm.analysis.<name>``).

``landscape``: how well an encoder's patch-token MSE tracks the true distance between states
(docs/encoder.md).
"""
