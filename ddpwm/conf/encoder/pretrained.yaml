# Our self-supervised ViT patch encoder (issue 8), frozen: `python train.py stage=encoder` writes it as
# <output_dir>/encoder.pt; select it with encoder=pretrained encoder.ckpt=PATH (or ckpt=PATH where the root
# config has a `ckpt` key). The checkpoint's image_size / patch_size must equal these; another is refused.
kind: pretrained
ckpt: ${oc.select:ckpt,null}
image_size: 64
patch_size: 8
dtype: float32
