"""TorchRL components for TEST: Tactile Ensemble Skill Transfer for robotic furniture assembly.

Subpackages follow TorchRL's taxonomy: :mod:`torchrl_test.envs` (the assembly cell),
:mod:`torchrl_test.data` (demonstrations and the offline dataset), :mod:`torchrl_test.transforms`
(reward and hindsight relabeling), :mod:`torchrl_test.modules` (the skill transformer),
:mod:`torchrl_test.objectives` (its losses), :mod:`torchrl_test.trainers` and
:mod:`torchrl_test.evaluation`. :mod:`torchrl_test.skills` holds the skill vocabulary and goal
distances that all of them share.
"""

__version__ = "0.1.0"
