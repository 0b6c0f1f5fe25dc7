"""The Tactile Ensemble Skill Transformer as TensorDict modules.

- :mod:`~torchrl_test.modules.tokenizers`: one tokenizer per modality;
- :mod:`~torchrl_test.modules.transformer`: the GPT-2 style causal backbone;
- :mod:`~torchrl_test.modules.heads`: the STM (skill logits) and TEPO (Gaussian ensemble) heads;
- :mod:`~torchrl_test.modules.skill_transformer`: the token layout (:class:`SkillTransformer`)
  and the full model (:class:`TESTModel`) with its TorchRL actors.
"""

from torchrl_test.modules.heads import EnsembleGaussianHead, SkillTransitionHead
from torchrl_test.modules.skill_transformer import (
    DEFAULT_MODALITIES,
    DISTRIBUTIONS,
    SkillTransformer,
    TESTModel,
    resolve_device,
)
from torchrl_test.modules.tokenizers import PixelTokenizer, TactileTokenizer, VectorTokenizer
from torchrl_test.modules.transformer import (
    CausalSelfAttention,
    CausalTransformer,
    TransformerBlock,
)

__all__ = [
    "CausalSelfAttention",
    "CausalTransformer",
    "DEFAULT_MODALITIES",
    "DISTRIBUTIONS",
    "EnsembleGaussianHead",
    "PixelTokenizer",
    "SkillTransformer",
    "SkillTransitionHead",
    "TESTModel",
    "TactileTokenizer",
    "TransformerBlock",
    "VectorTokenizer",
    "resolve_device",
]
