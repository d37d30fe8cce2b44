"""TransformerBlock: parameter layout of the official blocks, attention numerics, masks, dropout."""

from __future__ import annotations

import pytest
import torch
from einops import rearrange

from cage.nn.attention import MultiHeadAttention, TransformerBlock


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_match_the_official_blocks():
    # REFERENCE.md section 4: one perceiver block (either kind) at 512 = 4,201,472.
    cross_only = TransformerBlock(512, 8, cross_attention_dim=512, self_attention=False)
    self_only = TransformerBlock(512, 8)
    assert count(cross_only) == count(self_only) == 4_201_472
    assert count(self_only.self_attn) == 1_049_088
    assert count(self_only.ff) == 3_150_336
    # A UNet attention block at 256 channels: 3 LayerNorms + self-attn + cross-attn from 512-d + FF.
    unet_block = TransformerBlock(256, 8, cross_attention_dim=512)
    assert count(unet_block) == 3 * 512 + (4 * 256 * 256 + 256) + (2 * 256 * 256 + 2 * 512 * 256 + 256) + (
        256 * 2048 + 2048 + 1024 * 256 + 256
    )
    assert unet_block.self_attn.to_q.bias is None and unet_block.cross_attn.to_out.bias is not None


def _manual_attention(attn: MultiHeadAttention, x, context, mask):
    q = rearrange(attn.to_q(x), "b n (h d) -> b h n d", h=attn.num_heads)
    k = rearrange(attn.to_k(context), "b m (h d) -> b h m d", h=attn.num_heads)
    v = rearrange(attn.to_v(context), "b m (h d) -> b h m d", h=attn.num_heads)
    scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5
    scores = scores.masked_fill(~mask, float("-inf"))
    out = rearrange(scores.softmax(-1) @ v, "b h n d -> b n (h d)")
    return attn.to_out(out)


@pytest.mark.parametrize("per_batch_mask", [False, True])
def test_attention_equals_masked_softmax_attention(per_batch_mask: bool):
    torch.manual_seed(0)
    attn = MultiHeadAttention(16, num_heads=4, context_dim=12).eval()
    x, context = torch.randn(2, 5, 16), torch.randn(2, 7, 12)
    full_mask = torch.rand(2, 5, 7) > 0.5  # (b, n, m)
    full_mask[..., 0] = True  # every query attends somewhere
    if not per_batch_mask:
        full_mask[1] = full_mask[0]
    mask = full_mask if per_batch_mask else full_mask[0]
    expected = _manual_attention(attn, x, context, rearrange(full_mask, "b n m -> b 1 n m"))
    torch.testing.assert_close(attn(x, context, mask), expected, atol=1e-5, rtol=1e-5)


def test_masked_context_tokens_have_no_influence():
    torch.manual_seed(0)
    block = TransformerBlock(16, 4, cross_attention_dim=8).eval()
    x, cond = torch.randn(2, 3, 16), torch.randn(2, 6, 8)
    cross_mask = torch.ones(3, 6, dtype=torch.bool)
    cross_mask[:, 4:] = False
    changed = cond.clone()
    changed[:, 4:] += 10.0
    torch.testing.assert_close(
        block(x, cond, cross_mask=cross_mask), block(x, changed, cross_mask=cross_mask)
    )
    assert not torch.allclose(block(x, cond), block(x, changed))


def test_dropout_is_active_in_training_only():
    torch.manual_seed(0)
    block = TransformerBlock(16, 4, cross_attention_dim=16, dropout=0.5)
    x, cond = torch.randn(2, 3, 16), torch.randn(2, 4, 16)
    block.eval()
    torch.testing.assert_close(block(x, cond), block(x, cond))
    block.train()
    assert not torch.allclose(block(x, cond), block(x, cond))


def _attended(attn: MultiHeadAttention, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The attention's output before its projection, and the module's output."""
    seen = []
    handle = attn.to_out.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    out = attn(x)
    handle.remove()
    return seen[0], out


def test_attention_weight_dropout_is_its_own_knob():
    torch.manual_seed(0)
    x = torch.randn(2, 5, 16)
    # Dropout after the output projection only: the attention is the evaluation's, the output is not.
    attn = MultiHeadAttention(16, num_heads=4, dropout=0.5, attention_dropout=0.0)
    evaluated, evaluated_out = _attended(attn.eval(), x)
    trained, trained_out = _attended(attn.train(), x)
    torch.testing.assert_close(trained, evaluated)
    assert not torch.allclose(trained_out, evaluated_out)
    # On the weights only: the attention changes, the projection passes it on unchanged.
    attn = MultiHeadAttention(16, num_heads=4, dropout=0.0, attention_dropout=0.5)
    evaluated, _ = _attended(attn.eval(), x)
    trained, trained_out = _attended(attn.train(), x)
    assert not torch.allclose(trained, evaluated)
    torch.testing.assert_close(trained_out, attn.to_out(trained))
    # None follows `dropout`, through the block to both of its attentions.
    block = TransformerBlock(16, 4, cross_attention_dim=8, dropout=0.3)
    assert block.self_attn.attention_dropout == block.cross_attn.attention_dropout == 0.3
    block = TransformerBlock(16, 4, cross_attention_dim=8, dropout=0.3, attention_dropout=0.0)
    assert block.self_attn.attention_dropout == block.cross_attn.attention_dropout == 0.0
    assert block.self_attn.out_dropout.p == block.ff.dropout.p == 0.3


def test_bad_arguments_raise_with_the_value():
    with pytest.raises(ValueError, match="num_heads=3"):
        TransformerBlock(16, num_heads=3)
    with pytest.raises(ValueError, match="self_attention=False"):
        TransformerBlock(16, self_attention=False)
    with pytest.raises(ValueError, match="dropout=1.0"):
        TransformerBlock(16, dropout=1.0)
    with pytest.raises(ValueError, match="attention_dropout=-0.1"):
        TransformerBlock(16, attention_dropout=-0.1)
    with pytest.raises(ValueError, match="cond"):
        TransformerBlock(16, 4, cross_attention_dim=8)(torch.randn(1, 2, 16))
