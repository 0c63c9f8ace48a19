# Tiny pixel decoder for debug=smoke.
channel: 16
res_blocks: 1
res_channel: 8
stages: 1
