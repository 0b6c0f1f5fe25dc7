"""Evaluation of TEST and its baselines in the cell: rollouts, metrics, harness, reports.

- :mod:`~torchrl_test.evaluation.harness`: the evaluation env (:func:`make_eval_env`), fixed
  seeded initial states and evaluation runs on any registered piece (or spec), the furniture
  checks (:func:`check_furniture`, :func:`import_furniture_modules`) and the tables' pieces
  (:data:`TABLE_FURNITURE`);
- :mod:`~torchrl_test.evaluation.metrics`: ASR, AS, AR, steps per skill, 95% CIs over
  episodes and over training seeds, the return/steps correlation;
- :mod:`~torchrl_test.evaluation.report`: Table 1 / Table 2 and the return-to-go
  sweep (Markdown, CSV), t-SNE, bar plot, return against steps.
- :mod:`~torchrl_test.evaluation.figures`: the steps-per-skill bar plot of TEST against the
  demonstrator and the t-SNE of a label-free token and of the skill token.

The policies come from :func:`torchrl_test.methods.load_policy` (a learned method) or
:class:`torchrl_test.data.heuristics.HeuristicPolicy` (the demonstrator).
"""

from torchrl_test.evaluation.harness import (
    RAW_OBSERVATION_KEY,
    TABLE_FURNITURE,
    check_furniture,
    episode_cap,
    evaluate_policy,
    evaluate_skill,
    furniture_name,
    import_furniture_modules,
    initial_state_list,
    make_eval_env,
    rollout_evaluator,
)
from torchrl_test.evaluation.metrics import (
    MAX_STEPS,
    aggregate,
    aggregate_seeds,
    episode_metrics,
    mean_ci,
    normalized_return,
    return_steps_correlation,
    seed_ci,
    t_quantile,
    tracked_tip_error,
)

__all__ = [
    "MAX_STEPS",
    "RAW_OBSERVATION_KEY",
    "TABLE_FURNITURE",
    "aggregate",
    "aggregate_seeds",
    "check_furniture",
    "episode_cap",
    "episode_metrics",
    "evaluate_policy",
    "evaluate_skill",
    "furniture_name",
    "import_furniture_modules",
    "initial_state_list",
    "make_eval_env",
    "mean_ci",
    "normalized_return",
    "return_steps_correlation",
    "rollout_evaluator",
    "seed_ci",
    "t_quantile",
    "tracked_tip_error",
]

from torchrl_test.evaluation.figures import barplot_skill_steps, plot_tactile_episode, tsne_figures  # noqa: E402

__all__ += ["barplot_skill_steps", "plot_tactile_episode", "tsne_figures"]
