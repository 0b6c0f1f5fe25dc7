"""The Tactile Ensemble Skill Transformer as TensorDict modules.

- :mod:`~torchrl_test.modules.tokenizers`: one tokenizer per modality;
- :mod:`~torchrl_test.modules.transformer`: the GPT-2 style causal backbone;
- :mod:`~torchrl_test.modules.heads`: the STM (skill logits) and TEPO (Gaussian ensemble) heads;
- :mod:`~torchrl_test.modules.skill_transformer`: the token layout (:class:`SkillTransformer`)
  and the full model (:class:`TESTModel`) with its TorchRL actors;
- :mod:`~torchrl_test.modules.baselines`: the LSTM+GMM and BC+GSA policy networks;
- :mod:`~torchrl_test.modules.hierarchical`: :class:`HierarchicalPolicy`, the inference wrapper
  that keeps the context window and switches skills (Algorithm 1's inference);
- :mod:`~torchrl_test.modules.ensemble`: :class:`ActorEnsemble`, several actors acting as one.
"""

from torchrl_test.modules.baselines import GSAPolicyNet, LSTMGMMNet
from torchrl_test.modules.ensemble import ActorEnsemble, StackedTEST
from torchrl_test.modules.heads import EnsembleGaussianHead, SkillTransitionHead
from torchrl_test.modules.hierarchical import (
    SKILL_CHAIN,
    SKILL_SOURCES,
    HierarchicalPolicy,
    TESTInferenceWrapper,
    target_returns,
)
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
    "ActorEnsemble",
    "StackedTEST",
    "GSAPolicyNet",
    "HierarchicalPolicy",
    "TESTInferenceWrapper",
    "target_returns",
    "LSTMGMMNet",
    "SKILL_CHAIN",
    "SKILL_SOURCES",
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
