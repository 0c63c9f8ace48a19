"""Bring your checkpoints: DINO-WM and official DDP-WM checkpoints -> self-describing ddpwm checkpoints.

    python -m ddpwm.interop --from dino_wm --ckpt RUN/checkpoints/model_latest.pth --out dense.ckpt \\
        --stats DATA/wall            # -> dense.ckpt (+ dense.decoder.ckpt when the file holds a decoder)
    python -m ddpwm.interop --from ddp_wm --ckpt RUN/checkpoints/model_latest.pth --out ddpwm.ckpt --stats ...

The written files have the layout of ddpwm's stage checkpoints (``hyper_parameters`` stage / model / encoder /
data / stats + ``model.*`` weights), so ``load_world_model``, ``plan.py`` and the analyses read them. Reference
files are read without running code from them (:mod:`ddpwm.interop.safe_load`). See docs/interop.md.
"""

from ddpwm.interop.api import import_checkpoint
from ddpwm.interop.common import ImportRefused
from ddpwm.interop.safe_load import RefusedGlobal, load_reference_file

__all__ = ["ImportRefused", "RefusedGlobal", "import_checkpoint", "load_reference_file"]
