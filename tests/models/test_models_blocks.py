import torch
import torch.nn.functional as F

from ddpwm.models.blocks import attention


def test_head_dim_padding_leaves_attention_unchanged():
    """The zero-padding used for CUDA's fused kernels (head dim 101 -> 104) gives the same attention."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, n, 101, generator=g) for n in (7, 9, 9))
    mask = torch.rand(2, 1, 7, 9, generator=g) > 0.3
    mask[..., 0] = True
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    for pad_to in (1, 8):
        out = attention(q, k, v, mask, pad_to=pad_to)
        assert out.shape == ref.shape
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
