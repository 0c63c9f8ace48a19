import torch

from ddpwm.models.decoder import Decoder, DecoderConfig, images_to_target, to_uint8


def test_decoder_shapes_and_it_learns():
    torch.manual_seed(0)
    dec = Decoder(DecoderConfig(in_dim=16, channel=16, res_blocks=1, res_channel=8, stages=1))
    tokens = torch.randn(4, 16, 16)  # 4x4 grid -> 16 px
    images = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
    target = images_to_target(images, dec.output_size(4))
    assert target.shape == (4, 3, 16, 16) and target.min() >= -1 and target.max() <= 1
    opt = torch.optim.Adam(dec.parameters(), lr=1e-2)
    losses = []
    for _ in range(12):
        loss = torch.nn.functional.mse_loss(dec(tokens), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]
    out = to_uint8(dec(tokens))
    assert out.dtype == torch.uint8 and out.shape == (4, 3, 16, 16)
    two = Decoder(DecoderConfig(in_dim=8, channel=8, res_blocks=1, res_channel=4, stages=2))
    assert two(torch.randn(1, 196, 8)).shape == (1, 3, 224, 224)  # 14 -> 56 -> 224 as DINO-WM
