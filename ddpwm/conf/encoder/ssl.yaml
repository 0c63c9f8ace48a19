# Our self-supervised ViT patch encoder, frozen: `python pretrain.py` writes it as
# outputs/<experiment_name>/encoder/encoder.pt; select it with encoder=ssl encoder.ckpt=PATH (or ckpt=PATH where the
# root config has a `ckpt` key). The checkpoint's image_size / patch_size must equal these; another is refused.
kind: ssl
ckpt: ${oc.select:ckpt,null}
image_size: 64
patch_size: 8
dtype: float32
