# The pixel decoder at CPU scale (scale=cpu): 8 x 8 tokens -> 128 px (two x4 stages; the 64-px frames are
# upsampled to it for the loss), narrower than DINO-WM's (channel 384, 4 res blocks of 128).
channel: 96
res_blocks: 2
res_channel: 48
