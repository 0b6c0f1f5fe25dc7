"""A GPT-2 style causal transformer in plain PyTorch (pre-LayerNorm blocks, SDPA attention).

No Hugging Face dependency: attention is :func:`torch.nn.functional.scaled_dot_product_attention`,
which picks a fused kernel on CPU and CUDA.

Examples:
    >>> import torch
    >>> from torchrl_test.modules.transformer import CausalTransformer
    >>> net = CausalTransformer(embed_dim=32, num_layers=2, num_heads=4)
    >>> x = torch.randn(2, 12, 32)
    >>> net(x).shape
    torch.Size([2, 12, 32])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["CausalSelfAttention", "TransformerBlock", "CausalTransformer", "causal_padding_mask"]


def causal_padding_mask(valid: torch.Tensor) -> torch.Tensor:
    """Boolean attention mask ``[B, 1, L, L]`` (True = may attend) from a token validity mask ``[B, L]``.

    A query attends to earlier-or-equal positions whose token is valid. Every query may attend to
    itself, so a padding token never has an empty row (which would produce NaNs); real tokens never
    see padding.

    Examples:
        >>> import torch
        >>> causal_padding_mask(torch.tensor([[False, True, True]]))[0, 0].int()
        tensor([[1, 0, 0],
                [0, 1, 0],
                [0, 1, 1]], dtype=torch.int32)
    """
    length = valid.shape[-1]
    causal = torch.ones(length, length, dtype=torch.bool, device=valid.device).tril()
    eye = torch.eye(length, dtype=torch.bool, device=valid.device)
    return (causal & valid[:, None, None, :]) | eye


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention with a causal (optionally padding-aware) mask.

    Examples:
        >>> import torch
        >>> CausalSelfAttention(16, 2)(torch.randn(1, 5, 16)).shape
        torch.Size([1, 5, 16])
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.proj = nn.Linear(embed_dim, embed_dim)
        self.dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, attn_mask: torch.Tensor | None = None, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Attend from every position, or only from positions ``rows`` (then ``[B, len(rows), D]``)."""
        batch, length, dim = x.shape
        heads, head_dim = self.num_heads, dim // self.num_heads
        if rows is None:
            q, k, v = self.qkv(x).view(batch, length, 3, heads, head_dim).unbind(2)
        else:
            weight, bias = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, rows], weight[:dim], bias[:dim]).view(batch, len(rows), heads, head_dim)
            k, v = F.linear(x, weight[dim:], bias[dim:]).view(batch, length, 2, heads, head_dim).unbind(2)
            if attn_mask is None:
                attn_mask = torch.arange(length, device=x.device) <= rows[:, None]
            else:
                attn_mask = attn_mask[:, :, rows]
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))
        out = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=attn_mask,
            dropout_p=self.dropout if self.training else 0.0,
            is_causal=attn_mask is None,
        )
        out = self.proj(out.transpose(1, 2).reshape(batch, q.shape[2], dim))
        return self.resid_dropout(out) if self.training else out


class TransformerBlock(nn.Module):
    """Pre-LN GPT-2 block: ``x + attn(ln(x))`` then ``x + mlp(ln(x))``.

    Examples:
        >>> import torch
        >>> TransformerBlock(16, 2)(torch.randn(1, 3, 16)).shape
        torch.Size([1, 3, 16])
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float = 0.0, mlp_ratio: int = 4) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(embed_dim)
        self.attn = CausalSelfAttention(embed_dim, num_heads, dropout)
        self.ln_2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, mlp_ratio * embed_dim),
            nn.GELU(),  # exact GELU: faster than the tanh approximation on CPU
            nn.Linear(mlp_ratio * embed_dim, embed_dim),
            nn.Dropout(dropout),
        )

    def forward(
        self, x: torch.Tensor, attn_mask: torch.Tensor | None = None, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        residual = x if rows is None else x[:, rows]
        x = residual + self.attn(self.ln_1(x), attn_mask, rows)
        if self.training:
            return x + self.mlp(self.ln_2(x))
        up, act, down = self.mlp[0], self.mlp[1], self.mlp[2]  # the MLP without its (idle) dropout
        return x + down(act(up(self.ln_2(x))))


class CausalTransformer(nn.Module):
    """A stack of :class:`TransformerBlock` with learned positions, embedding dropout and a final LN.

    Args:
        embed_dim: token size.
        num_layers: number of blocks.
        num_heads: attention heads per block.
        dropout: dropout on embeddings, attention and residual branches.
        max_tokens: maximum sequence length (size of the learned position table).

    ``forward(x, valid=None, rows=None)`` takes tokens ``[B, L, D]`` and an optional validity mask
    ``[B, L]`` (True = real token); without a mask (or when it is all True) attention is plain
    causal. With ``rows`` (positions), only those outputs are computed in the last block and
    returned (``[B, len(rows), D]``), which saves most of that block when few tokens are read out.

    Examples:
        >>> import torch
        >>> net = CausalTransformer(16, num_layers=1, num_heads=2, max_tokens=8).eval()
        >>> x = torch.randn(2, 8, 16)
        >>> net(x, valid=torch.ones(2, 8, dtype=torch.bool)).shape
        torch.Size([2, 8, 16])
        >>> rows = torch.tensor([2, 5])
        >>> torch.allclose(net(x, rows=rows), net(x)[:, rows], atol=1e-6)
        True
    """

    def __init__(
        self,
        embed_dim: int = 128,
        num_layers: int = 3,
        num_heads: int = 4,
        dropout: float = 0.1,
        max_tokens: int = 1024,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.max_tokens = max_tokens
        self.position = nn.Embedding(max_tokens, embed_dim)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(TransformerBlock(embed_dim, num_heads, dropout) for _ in range(num_layers))
        self.ln_f = nn.LayerNorm(embed_dim)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, std=0.02)

    def forward(
        self, x: torch.Tensor, valid: torch.Tensor | None = None, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        length = x.shape[1]
        if length > self.max_tokens:
            raise ValueError(f"sequence of {length} tokens exceeds max_tokens={self.max_tokens}")
        x = x + self.position.weight[:length]
        if self.training:
            x = self.drop(x)
        attn_mask = None
        # Eager: no mask at all for a window without padding (the fast path). Traced by
        # torch.compile or under vmap the test would break the graph: always build the mask.
        if valid is not None and (torch.compiler.is_compiling() or torch._C._functorch.is_batchedtensor(valid)
                                  or not bool(valid.all())):
            attn_mask = causal_padding_mask(valid)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, attn_mask, rows if i == last else None)
        return self.ln_f(x)
