# No callbacks (no checkpoints are written: a later stage cannot find this one).
