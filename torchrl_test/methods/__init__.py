"""Every method of the paper's tables: its spec, its preprocessing, its training and its checkpoints.

- :mod:`~torchrl_test.methods.registry`: one :class:`MethodSpec` per method (:data:`METHODS`);
- :mod:`~torchrl_test.methods.preprocessing`: the frame, standardization and skill labels of its
  data (:func:`data_transform`) and of its env at deployment (:func:`env_transform`);
- :mod:`~torchrl_test.methods.training`: :func:`train_method`, the one training path;
- :mod:`~torchrl_test.methods.checkpoint`: policy checkpoints and :func:`load_policy`;
- :mod:`~torchrl_test.methods.pretrained`: the policies shipped with the package
  (``load_policy("pretrained:test")``).
"""

from torchrl_test.methods.checkpoint import (
    POLICY_CHECKPOINT_FORMAT,
    LayoutError,
    check_layout,
    env_layout,
    load_policy,
    make_policy,
    read_checkpoint,
    write_policy_checkpoint,
)
from torchrl_test.methods.preprocessing import (
    PREPROCESS_FIELDS,
    check_preprocess,
    data_transform,
    env_transform,
)
from torchrl_test.methods.pretrained import pretrained_manifest, pretrained_names
from torchrl_test.methods.registry import LEARNED_METHODS, METHODS, MethodSpec, get_method
from torchrl_test.methods.training import (
    CONFIG_SECTIONS,
    RETURN_QUANTILES,
    check_config,
    return_quantiles,
    rtg_scale_of,
    segment_returns,
    target_return_of,
    top_segments,
    train_method,
    window_buffer,
)

__all__ = [
    "CONFIG_SECTIONS", "LEARNED_METHODS", "METHODS", "POLICY_CHECKPOINT_FORMAT", "PREPROCESS_FIELDS",
    "RETURN_QUANTILES", "LayoutError", "MethodSpec", "check_config", "check_layout", "check_preprocess",
    "data_transform", "env_layout", "env_transform", "get_method", "load_policy", "make_policy",
    "pretrained_manifest", "pretrained_names", "read_checkpoint", "return_quantiles", "rtg_scale_of",
    "segment_returns", "target_return_of", "top_segments", "train_method", "window_buffer",
    "write_policy_checkpoint",
]
