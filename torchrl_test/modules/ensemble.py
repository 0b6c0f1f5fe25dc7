"""Several actors acting as one: :class:`ActorEnsemble` (a deep ensemble of trained networks).

Members that are TEST actors of one build (:meth:`TESTModel.make_actor
<torchrl_test.modules.TESTModel.make_actor>` over networks of the same sizes, as the seeds of one
method are) act batched: their weights are stacked along a leading member dimension and one pass
of batched matrix products computes every member at once (:class:`StackedTEST`), so ``K`` members
cost far less than ``K`` passes. Other members are called one after the other.

Examples:
    >>> import torch
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.modules import TESTModel
    >>> window = synthetic_trajectories(1, seed=0)[:6].unsqueeze(0)
    >>> nets = [TESTModel.from_example(window, embed_dim=16, num_layers=1, num_heads=2, seed=s).eval() for s in (0, 1)]
    >>> ensemble = ActorEnsemble([net.make_actor() for net in nets])
    >>> ensemble.batched
    True
    >>> with torch.no_grad():
    ...     batched, looped = ensemble(window.copy()), ensemble.forward_looped(window.copy())
    >>> torch.testing.assert_close(batched["action"], looped["action"])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torch import nn

from torchrl_test.modules.skill_transformer import SkillTransformer, TESTModel, _mode_network
from torchrl_test.modules.tokenizers import TactileTokenizer, VectorTokenizer
from torchrl_test.modules.transformer import causal_padding_mask

__all__ = ["ActorEnsemble", "StackedTEST"]


class ActorEnsemble(TensorDictModuleBase):
    """Several deployed actors acting as one: the mean of their actions and, where every member
    writes skill logits, the log of the mean of their skill probabilities.

    The members read the same input; the other outputs (embeddings, the Gaussian's parameters)
    are the first member's. :func:`~torchrl_test.methods.load_policy` builds one from a list of
    checkpoints, such as the training seeds of one method: a deep ensemble over independently
    trained networks, where TEPO's heads share one encoder.

    Args:
        actors: the members.

    Keyword Args:
        action_key, skill_logits_key: the entries averaged over the members.
        batched: act through :class:`StackedTEST` (every member in one batched pass). ``None``
            (default): when the members allow it (TEST actors of one build, a diagonal Gaussian,
            vector and tactile tokenizers); ``True`` refuses members that do not; ``False``: call
            them one after the other. The batched pass runs for deterministic actions without
            gradients in evaluation mode (deployment); otherwise, or when the members drop
            different modalities, the members are called one after the other
            (:meth:`forward_looped`). Its results equal the looped ones to float tolerance.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> members = [TensorDictModule(lambda x, c=c: x + c, in_keys=["x"], out_keys=["action"]) for c in (0.0, 2.0)]
        >>> ActorEnsemble(members)(TensorDict({"x": torch.zeros(1, 2)}, [1]))["action"].tolist()
        [[1.0, 1.0]]
    """

    def __init__(self, actors: Sequence[TensorDictModuleBase], *, action_key: NestedKey = "action",
                 skill_logits_key: NestedKey = "skill_logits", batched: bool | None = None) -> None:
        super().__init__()
        if len(actors) < 1:
            raise ValueError("ActorEnsemble needs at least one actor")
        self.actors = torch.nn.ModuleList(actors)
        self.action_key, self.skill_logits_key = action_key, skill_logits_key
        self.in_keys = list(dict.fromkeys(k for a in actors for k in a.in_keys))
        self.out_keys = list(actors[0].out_keys)
        stacked, reason = None, "batched=False"
        if batched is not False:
            stacked, reason = StackedTEST.of(actors, action_key=action_key, skill_logits_key=skill_logits_key)
        if batched and stacked is None:
            raise ValueError(f"ActorEnsemble(batched=True): the members cannot act batched ({reason})")
        self.stacked = stacked

    @property
    def batched(self) -> bool:
        """Whether the members act in one batched pass (when :meth:`forward` allows it)."""
        return self.stacked is not None

    def forward(self, tensordict: TensorDictBase, *, last_step: bool = False) -> TensorDictBase:
        """The ensemble's outputs on ``tensordict`` (a ``[..., H]`` window for TEST members), or with
        ``last_step`` a TensorDict of the outputs at its last step alone (batch ``[..., 1]``): what
        an inference wrapper reads, and all a batched pass computes of the last block and heads."""
        if self.stacked is not None and self.stacked.applies():
            return self.stacked(tensordict if last_step else tensordict.copy(), last_step=last_step)
        out = self.forward_looped(tensordict)
        return out[..., -1:] if last_step else out

    def forward_looped(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The members called one after the other, each on its own shallow copy of the input."""
        outs = [actor(tensordict.copy()) for actor in self.actors]
        out = outs[0]
        out.set(self.action_key, torch.stack([o.get(self.action_key) for o in outs]).mean(0))
        logits = [o.get(self.skill_logits_key, None) for o in outs]
        if all(x is not None for x in logits):
            log_p = torch.stack([x.log_softmax(-1) for x in logits])
            out.set(self.skill_logits_key, log_p.logsumexp(0) - math.log(len(logits)))
        return out


def _linear(x: torch.Tensor, transposed: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``K`` linear layers at once: ``x [K, M, in]``, ``transposed [K, in, out]`` -> ``[K, M, out]``."""
    if bias is None:
        return torch.bmm(x, transposed)
    return torch.baddbmm(bias.unsqueeze(1), x, transposed)


def _shared_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``K`` linear layers of one input: ``x [..., in]`` -> ``[K, ..., out]`` (one matrix product)."""
    k, out = weight.shape[:2]
    y = F.linear(x, weight.reshape(k * out, -1), bias.reshape(k * out))
    return y.unflatten(-1, (k, out)).movedim(-2, 0)


def _layer_norm(x: torch.Tensor, norm: nn.LayerNorm, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``K`` layer norms at once: ``x [K, M, D]``, their affine parameters ``[K, D]``."""
    return F.layer_norm(x, norm.normalized_shape, eps=norm.eps) * weight.unsqueeze(1) + bias.unsqueeze(1)


class StackedTEST(nn.Module):
    """``K`` TEST actors of one build acting as one batched network (evaluation mode).

    The members' parameters are stacked along a leading member dimension when it is built (a
    deployed ensemble's weights do not change; after changing a member's, call :meth:`refresh`).
    A call computes every member's TEST model on the same window with batched matrix products
    (``torch.baddbmm``, one convolution with the members' filters side by side, shared-input
    layers as one product) and writes what :meth:`ActorEnsemble.forward_looped` writes: the
    members' mean action, the log of their mean skill probabilities, the first member's other
    outputs.

    Build it with :meth:`of`, which says why members cannot be stacked.
    """

    def __init__(self, actors: Sequence[TensorDictModuleBase], networks: Sequence[TESTModel], sample_key: NestedKey,
                 default_interaction: InteractionType, *, action_key: NestedKey, skill_logits_key: NestedKey) -> None:
        super().__init__()
        self.size = len(networks)
        self._networks = list(networks)  # not submodules: the ensemble holds them through its actors
        self.sample_key, self.default_interaction = sample_key, default_interaction
        self.action_key, self.skill_logits_key = action_key, skill_logits_key
        self._name = {id(p): name for name, p in networks[0].named_parameters()}
        self._buffer = {name: f"stack_{i}" for i, name in enumerate(self._name.values())}
        # the linear layers read as batched products, by identity: their weights stored transposed
        self._linears = {id(m): (f"transposed_{i}", name) for i, (name, m) in enumerate(
            (name, m) for name, m in networks[0].named_modules() if isinstance(m, nn.Linear))}
        self.refresh()

    def refresh(self) -> None:
        """Stack the members' parameters again (after their weights changed)."""
        members = [dict(net.named_parameters()) for net in self._networks]
        with torch.no_grad():
            for name, buffer in self._buffer.items():
                self.register_buffer(buffer, torch.stack([m[name].detach() for m in members]), persistent=False)
            for buffer, name in self._linears.values():
                weight = getattr(self, self._buffer[f"{name}.weight"])
                self.register_buffer(buffer, weight.transpose(1, 2).contiguous(), persistent=False)
            head = self._networks[0].tepo.module
            weight = self._p(head.layer2)  # [K, G*E, hid, o] -> [K*E, hid, G*o]: one product for every group
            members, groups = head.ensemble_size, weight.shape[1] // head.ensemble_size
            weight = weight.unflatten(1, (groups, members)).permute(0, 2, 3, 1, 4)
            self.register_buffer("output_layers", weight.reshape(self.size * members, weight.shape[2], -1).contiguous(),
                                 persistent=False)

    @classmethod
    def of(cls, actors: Sequence[TensorDictModuleBase], *, action_key: NestedKey = "action",
           skill_logits_key: NestedKey = "skill_logits") -> tuple[StackedTEST | None, str]:
        """``(StackedTEST, "")`` for members that can act batched, else ``(None, why not)``."""
        if len(actors) < 2:
            return None, "a single member"
        parts = [_mode_network(actor) for actor in actors]
        if any(part is None for part in parts):
            return None, "a member is not a deterministic Gaussian actor (TESTModel.make_actor())"
        networks = [part[0] for part in parts]
        if any(type(net) is not TESTModel for net in networks):
            return None, "a member's network is not a TESTModel"
        if len({(part[1], part[2], part[3]) for part in parts}) != 1 or parts[0][1] != action_key:
            return None, "the members write their actions under other keys"
        first = networks[0]
        if first.covariance != "diag":
            return None, "full-covariance heads"
        if first.skill_logits_key != skill_logits_key:
            return None, f"the members write skill logits under {first.skill_logits_key!r}"
        if any(not isinstance(first.encoder.tokenizers[m], (VectorTokenizer, TactileTokenizer))
               for m in first.encoder.tokenizers):
            return None, "a pixel tokenizer"
        if len({_build(net) for net in networks}) != 1:
            return None, "the members' networks are built otherwise (sizes, keys, modalities, scales)"
        layouts = [[(n, p.shape, p.dtype, p.device) for n, p in net.named_parameters()] for net in networks]
        if any(layout != layouts[0] for layout in layouts) or any(b is not None for _, b in first.named_buffers()):
            return None, "the members' parameters differ in names, shapes, dtypes or devices"
        return cls(actors, networks, parts[0][1], parts[0][3], action_key=action_key,
                   skill_logits_key=skill_logits_key), ""

    def applies(self) -> bool:
        """Whether a call now gives what the looped members would: deterministic actions, no
        gradients, evaluation mode, the same modalities dropped by every member."""
        if torch.is_grad_enabled() or (interaction_type() or self.default_interaction) is not InteractionType.DETERMINISTIC:
            return False
        dropped = self._networks[0].encoder.dropped_modalities
        return not any(net.training or net.encoder.dropped_modalities != dropped for net in self._networks)

    def _p(self, module: nn.Module, name: str = "weight") -> torch.Tensor:
        """The members' stacked ``module.<name>`` (``[K, ...]``), ``module`` being the first member's."""
        return getattr(self, self._buffer[self._name[id(getattr(module, name))]])

    def _apply_linear(self, module: nn.Linear, x: torch.Tensor) -> torch.Tensor:
        """The members' ``module`` (the first member's) on ``x [K, M, in]``."""
        bias = self._p(module, "bias") if module.bias is not None else None
        return _linear(x, getattr(self, self._linears[id(module)][0]), bias)

    # -- the TEST model over K members -------------------------------------------------------
    def _tokenize(self, tok: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """``[K, N, H, D]`` tokens of a shared ``[N, H, *feature]`` input."""
        if isinstance(tok, VectorTokenizer):
            x = x.to(tok.proj.weight.dtype)
            if tok.scale != 1.0:
                x = x * tok.scale
            return _shared_linear(x, self._p(tok.proj), self._p(tok.proj, "bias"))
        lead = x.shape[:-4]
        pads, channels, rows, cols = tok.in_shape
        conv = tok.conv[0]
        weight, bias = self._p(conv), self._p(conv, "bias")
        y = F.conv2d(x.to(tok.proj.weight.dtype).reshape(-1, channels, rows, cols), weight.flatten(0, 1),
                     bias.flatten(), stride=conv.stride, padding=conv.padding)
        y = tok.conv[1](y)
        y = y.unflatten(1, (self.size, -1)).unflatten(0, (-1, pads)).movedim(2, 0)  # [K, NH, pads, C', r', c']
        features = y.reshape(self.size, lead.numel(), -1)
        return self._apply_linear(tok.proj, features).unflatten(1, lead)

    def _encode(self, encoder: SkillTransformer, tensordict: TensorDictBase, last_step: bool = False) -> torch.Tensor:
        """Every member's hidden state of the skill tokens, ``[K, N, H, D]`` (``[K, N, 1, D]``: the
        last step's, ``last_step``)."""
        inputs = encoder.read_window(tensordict)
        k, (n, horizon), dim = self.size, inputs.skill.shape, encoder.embed_dim
        tokens = [self._tokenize(encoder.rtg_tokenizer, inputs.return_to_go)]
        for name in encoder.modalities:
            if name in encoder.dropped_modalities:
                tokens.append(self._p(encoder.missing_tokens, name)[:, None, None].expand(k, n, horizon, dim))
            else:
                tokens.append(self._tokenize(encoder.tokenizers[name], inputs.observations[name]))
        tokens.append(self._p(encoder.skill_tokenizer)[:, inputs.skill])
        tokens.append(self._tokenize(encoder.action_tokenizer, inputs.action))
        per_step = torch.stack(tokens, dim=-2)  # [K, N, H, T, D]
        timestep = self._p(encoder.timestep_embedding)[:, inputs.timestep].unsqueeze(-2)
        per_step = per_step + timestep + self._p(encoder, "token_type")[:, None, None]
        length = horizon * encoder.tokens_per_step
        backbone = encoder.backbone
        x = per_step.reshape(k, n * length, dim)
        x = (x.view(k, n, length, dim) + self._p(backbone.position)[:, None, :length]).view(k, n * length, dim)
        attn_mask = None
        if inputs.valid is not None and not bool(inputs.valid.all()):
            attn_mask = causal_padding_mask(inputs.valid).expand(k, -1, -1, -1, -1).flatten(0, 1)
        steps = torch.arange(horizon - 1 if last_step else 0, horizon, device=x.device)
        rows = steps * encoder.tokens_per_step + encoder.skill_token
        last = len(backbone.blocks) - 1
        for i, block in enumerate(backbone.blocks):
            x = self._block(block, x, n, length, attn_mask, rows if i == last else None)
        x = _layer_norm(x, backbone.ln_f, self._p(backbone.ln_f), self._p(backbone.ln_f, "bias"))
        return x.view(k, n, len(rows), dim)

    def _block(self, block: nn.Module, x: torch.Tensor, n: int, length: int, attn_mask: torch.Tensor | None,
               rows: torch.Tensor | None) -> torch.Tensor:
        """One :class:`~torchrl_test.modules.TransformerBlock` of every member: ``x [K, N * L, D]``
        -> ``[K, N * L', D]`` (``L' = len(rows)`` with ``rows``)."""
        k, dim = self.size, x.shape[-1]
        attn = block.attn
        heads = attn.num_heads
        h = _layer_norm(x, block.ln_1, self._p(block.ln_1), self._p(block.ln_1, "bias"))
        qkv = self._apply_linear(attn.qkv, h).view(k * n, length, 3, heads, dim // heads)
        q, key, value = (t.transpose(1, 2) for t in qkv.unbind(2))  # [K*N, heads, L, hd]
        residual = x
        if rows is None:
            out = F.scaled_dot_product_attention(q, key, value, attn_mask=attn_mask, is_causal=attn_mask is None)
        else:
            q = q[:, :, rows]
            mask = attn_mask[:, :, rows] if attn_mask is not None else torch.arange(length, device=x.device) <= rows[:, None]
            out = F.scaled_dot_product_attention(q, key, value, attn_mask=mask)
            residual = x.view(k, n, length, dim)[:, :, rows].reshape(k, -1, dim)
        out = out.transpose(1, 2).reshape(k, -1, dim)
        x = residual + self._apply_linear(attn.proj, out)
        up, act, down = block.mlp[0], block.mlp[1], block.mlp[2]
        h = _layer_norm(x, block.ln_2, self._p(block.ln_2), self._p(block.ln_2, "bias"))
        return x + self._apply_linear(down, act(self._apply_linear(up, h)))

    def _skill_logits(self, stm: nn.Module, hidden: torch.Tensor) -> torch.Tensor:
        """The members' STM logits ``[K, M, S]`` of ``hidden [K, M, D]``."""
        for layer in stm.net:
            hidden = self._apply_linear(layer, hidden) if isinstance(layer, nn.Linear) else layer(hidden)
        return hidden

    def _gaussians(self, head: nn.Module, hidden: torch.Tensor, skill: torch.Tensor):
        """The members' TEPO outputs (as :class:`~torchrl_test.modules.heads.EnsembleGaussianHead`),
        each with a leading member dimension, for ``hidden [K, M, D]`` and ``skill [M]``."""
        k = self.size
        x = hidden
        if head.skill_embedding is not None:
            embedding = self._p(head.skill_embedding)[:, skill]
            x = torch.cat([hidden, embedding], dim=-1)
        y = F.gelu(self._apply_linear(head.layer1, x))
        y = y.unflatten(-1, (head.ensemble_size, -1))  # [K, M, E, hid]
        members, m = head.ensemble_size, y.shape[1]
        bias = self._p(head.layer2, "bias")  # [K, G*E, o]
        groups = bias.shape[1] // members
        products = torch.bmm(y.permute(0, 2, 1, 3).reshape(k * members, m, -1), self.output_layers)
        products = products.view(k, members, m, groups, -1)  # every group's output layer
        bias = bias.unflatten(1, (groups, members))  # [K, G, E, o]
        if head.skill_heads:
            index = torch.arange(m, device=y.device)
            y = products[:, :, index, skill].transpose(1, 2) + bias[:, skill]
        else:
            y = products[:, :, :, 0].transpose(1, 2) + bias[:, 0].unsqueeze(1)
        member_loc, raw_scale = y[..., : head.action_dim], y[..., head.action_dim:]
        loc = member_loc.mean(-2)
        uncertainty = (member_loc - loc.unsqueeze(-2)).pow(2).mean(-2).sqrt()
        member_scale = head._positive(raw_scale)
        scale = (member_scale.pow(2).mean(-2) + uncertainty.pow(2)).sqrt()
        return loc, scale, member_loc, member_scale, uncertainty

    def forward(self, tensordict: TensorDictBase, *, last_step: bool = False) -> TensorDictBase:
        """The members' outputs written into ``tensordict`` (``last_step``: a TensorDict of the
        outputs at the window's last step alone, batch ``[..., 1]``)."""
        net = self._networks[0]
        encoder = net.encoder
        hidden = self._encode(encoder, tensordict, last_step)  # [K, N, R, D]
        k, lead = self.size, tensordict.batch_size
        if last_step:
            lead = torch.Size([*lead[:-1], 1])
        flat = hidden.reshape(k, -1, hidden.shape[-1])
        logits = self._skill_logits(net.stm.module, flat)
        skill = tensordict.get(net.tepo.in_keys[1])[..., -lead[-1]:].reshape(-1).long()
        outputs = self._gaussians(net.tepo.module, flat, skill)
        out = TensorDict(batch_size=lead, device=tensordict.device) if last_step else tensordict
        out.set(encoder.out_key, hidden[0].reshape(*lead, -1))
        for key, value in zip(net.tepo.out_keys, outputs, strict=True):
            out.set(key, value[0].reshape(*lead, *value.shape[2:]))
        out.set(self.action_key, outputs[0].mean(0).reshape(*lead, -1))
        log_p = logits.log_softmax(-1).logsumexp(0) - math.log(k)
        out.set(self.skill_logits_key, log_p.reshape(*lead, -1))
        return out


def _build(net: TESTModel) -> tuple:
    """What the stacked pass reads of a network besides its parameters' values."""
    enc, head = net.encoder, net.tepo.module
    tokenizers = tuple((m, type(t).__name__, getattr(t, "scale", None), getattr(t, "in_shape", None))
                       for m, t in enc.tokenizers.items())
    keys = (enc.return_to_go_key, tuple(enc.modality_keys.items()), enc.skill_key, enc.action_key,
            enc.timestep_key, enc.mask_key, enc.out_key, tuple(net.stm.out_keys), tuple(net.tepo.in_keys),
            tuple(net.tepo.out_keys))
    blocks = tuple((b.attn.num_heads, b.ln_1.eps, b.ln_2.eps, b.mlp[1].approximate) for b in enc.backbone.blocks)
    stm = tuple(type(layer).__name__ + str(getattr(layer, "approximate", "")) for layer in net.stm.module.net)
    return (enc.modalities, tuple(enc.feature_shapes.items()), enc.tokens_per_step, enc.context_length,
            enc.max_timestep, enc.rtg_tokenizer.scale, enc.action_tokenizer.scale, tokenizers, keys, blocks,
            enc.backbone.ln_f.eps, stm, head.ensemble_size, head.skill_heads, head.min_scale, head.scale_bias,
            head.action_dim, head.covariance)
