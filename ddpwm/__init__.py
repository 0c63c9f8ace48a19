"""ddpwm: efficient latent world models for robot planning (DDP-WM and the DINO-WM dense baseline)."""

import os as _os

# Offline by default: nothing in ddpwm may try the network or spam stdout.
_os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

__version__ = "0.1.0"
