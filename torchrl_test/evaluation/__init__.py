"""Evaluation of TEST and its baselines in the cell: hierarchical inference, metrics, harness, reports.

- :mod:`~torchrl_test.evaluation.policy`: :class:`HierarchicalPolicy` (Algorithm 1's inference)
  and :func:`make_eval_env`;
- :mod:`~torchrl_test.evaluation.methods`: every method of the tables, trained
  (:func:`train_method`) and loaded (:func:`load_policy`);
- :mod:`~torchrl_test.evaluation.metrics`: ASR, AS, AR, steps per skill, 95% CIs;
- :mod:`~torchrl_test.evaluation.harness`: fixed seeded initial states and evaluation runs;
- :mod:`~torchrl_test.evaluation.report`: Table 1 / Table 2 (Markdown, CSV), t-SNE, bar plot.
"""

from torchrl_test.evaluation.harness import (
    FURNITURE,
    check_furniture,
    evaluate_policy,
    evaluate_skill,
    initial_state_list,
    rollout_evaluator,
)
from torchrl_test.evaluation.methods import (
    LEARNED_METHODS,
    METHODS,
    LayoutError,
    check_method,
    load_policy,
    read_checkpoint,
    train_method,
)
from torchrl_test.evaluation.metrics import (
    MAX_STEPS,
    aggregate,
    episode_metrics,
    mean_ci,
    normalized_return,
    tracked_tip_error,
)
from torchrl_test.evaluation.policy import SKILL_CHAIN, HierarchicalPolicy, make_eval_env

__all__ = [
    "FURNITURE",
    "HierarchicalPolicy",
    "LEARNED_METHODS",
    "LayoutError",
    "MAX_STEPS",
    "METHODS",
    "SKILL_CHAIN",
    "aggregate",
    "check_furniture",
    "check_method",
    "episode_metrics",
    "evaluate_policy",
    "evaluate_skill",
    "initial_state_list",
    "load_policy",
    "make_eval_env",
    "mean_ci",
    "normalized_return",
    "read_checkpoint",
    "rollout_evaluator",
    "tracked_tip_error",
    "train_method",
]
