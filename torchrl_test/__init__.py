"""TorchRL components for TEST: Tactile Ensemble Skill Transfer for robotic furniture assembly.

Subpackages follow TorchRL's taxonomy: :mod:`torchrl_test.envs` (the assembly cell),
:mod:`torchrl_test.data` (demonstrations and the offline dataset), :mod:`torchrl_test.transforms`
(reward, hindsight relabeling, the hole's frame, the dataset's standardization),
:mod:`torchrl_test.modules` (the skill transformer and the hierarchical policy),
:mod:`torchrl_test.objectives` (its losses), :mod:`torchrl_test.trainers`,
:mod:`torchrl_test.methods` (every method of the tables: its preprocessing, training and
checkpoints) and :mod:`torchrl_test.evaluation`. :mod:`torchrl_test.skills` holds the skill
vocabulary and goal distances that all of them share.
"""

__version__ = "0.1.0"
