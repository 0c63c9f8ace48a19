# DINO-WM-style pixel decoder (VQ-VAE decoder, quantisation off): 14x14 tokens -> 224 px (two x4 stages).
kind: decoder
channel: 384
res_blocks: 4
res_channel: 128
stages: 2
