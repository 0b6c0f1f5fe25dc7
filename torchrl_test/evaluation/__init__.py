"""Evaluation of TEST and its baselines in the cell: rollouts, metrics, harness, reports.

- :mod:`~torchrl_test.evaluation.harness`: the evaluation env (:func:`make_eval_env`), fixed
  seeded initial states and evaluation runs;
- :mod:`~torchrl_test.evaluation.metrics`: ASR, AS, AR, steps per skill, 95% CIs;
- :mod:`~torchrl_test.evaluation.report`: Table 1 / Table 2 (Markdown, CSV), t-SNE, bar plot.

The policies come from :func:`torchrl_test.methods.load_policy` (a learned method) or
:class:`torchrl_test.data.heuristics.HeuristicPolicy` (the demonstrator).
"""

from torchrl_test.evaluation.harness import (
    FURNITURE,
    RAW_OBSERVATION_KEY,
    check_furniture,
    evaluate_policy,
    evaluate_skill,
    initial_state_list,
    make_eval_env,
    rollout_evaluator,
)
from torchrl_test.evaluation.metrics import (
    MAX_STEPS,
    aggregate,
    episode_metrics,
    mean_ci,
    normalized_return,
    tracked_tip_error,
)

__all__ = [
    "FURNITURE",
    "MAX_STEPS",
    "RAW_OBSERVATION_KEY",
    "aggregate",
    "check_furniture",
    "episode_metrics",
    "evaluate_policy",
    "evaluate_skill",
    "initial_state_list",
    "make_eval_env",
    "mean_ci",
    "normalized_return",
    "rollout_evaluator",
    "tracked_tip_error",
]
