"""What a learned method's data goes through: its frame, its standardization, its skill labels.

:func:`data_transform` computes the statistics of a dataset and returns the transform its
training samples pass through (:class:`~torchrl_test.transforms.ConstantSkill` for a method not
conditioned on skills, :class:`~torchrl_test.transforms.HoleFrame`,
:class:`~torchrl_test.transforms.DatasetNorm`) with the record a checkpoint keeps;
:func:`env_transform` rebuilds from that record the transform of the env the policy is deployed
on: the same frame and standardization, observations forward and the action back.

Examples:
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> steps = synthetic_trajectories(2, seed=0)
    >>> transform, record = data_transform("test", steps, {"frame": "skill", "modalities": ["proprio", "vision"]})
    >>> sorted(record), sorted(record["observation_stats"])
    (['action_stats', 'frame', 'observation_stats'], ['proprio', 'vision'])
    >>> round(float(transform(steps.clone(False))["action"][:, 0].std()), 3)
    1.0
    >>> env_transform(record)
    Compose(
        HoleFrame(frame='skill', world_skills=[0]),
        DatasetNorm(modalities=['proprio', 'vision'], actions=True))
"""

from __future__ import annotations

from collections.abc import Mapping

from tensordict import TensorDictBase
from torchrl.envs.transforms import Compose

from torchrl_test.methods.registry import MethodSpec, get_method
from torchrl_test.transforms import (
    ConstantSkill,
    DatasetNorm,
    HoleFrame,
    action_stats,
    check_frame,
    ignored_entries,
    observation_stats,
    squashed_entries,
)

__all__ = ["PREPROCESS_FIELDS", "check_preprocess", "data_transform", "env_transform"]

#: The fields of a ``preprocess`` configuration (``recipes/config/training.yaml``), all optional.
PREPROCESS_FIELDS = ("frame", "modalities", "squash", "ignore", "standardize_actions")


def check_preprocess(preprocess: Mapping) -> None:
    """Raise a ``KeyError`` or ``ValueError`` naming the field of a bad ``preprocess`` configuration
    (an unknown field, frame, observation field or squash scale), before any data is read."""
    unknown = set(preprocess) - set(PREPROCESS_FIELDS)
    if unknown:
        raise KeyError(f"unknown preprocess fields {sorted(unknown)}; known: {list(PREPROCESS_FIELDS)}")
    check_frame(preprocess.get("frame", "skill"))
    squashed_entries(dict(preprocess.get("squash") or {}))
    ignored_entries(list(preprocess.get("ignore") or ()))


def data_transform(method: str | MethodSpec, steps: TensorDictBase, preprocess: Mapping) -> tuple[Compose, dict]:
    """The transform of ``method``'s training samples, fitted on flat ``[N]`` ``steps``, and its record.

    ``preprocess`` (:data:`PREPROCESS_FIELDS`): ``frame`` (``"skill"``, ``"hole"`` or
    ``"world"``; read through :meth:`MethodSpec.frame`), ``modalities`` the observations read
    (those the method drops are skipped), ``squash`` ``{field: scale}`` and ``ignore``
    ``[field, ...]`` over the observation fields, ``standardize_actions``. The statistics are
    those of the steps in the method's frame. The record, ``{"frame", "observation_stats",
    "action_stats"}``, is what :func:`env_transform` deploys.
    """
    spec = get_method(method)
    check_preprocess(preprocess)
    if steps.batch_dims != 1:
        raise ValueError(f"data_transform fits on flat [N] steps, got batch size {tuple(steps.batch_size)}")
    frame = spec.frame(preprocess.get("frame", "skill"))
    modalities = spec.modalities(preprocess.get("modalities", ("proprio", "vision", "tactile")))
    hole_frame = HoleFrame(frame)
    framed = hole_frame(ConstantSkill()(steps.clone(False)) if not spec.skill_conditioned else steps.clone(False))
    stats = observation_stats(framed, modalities, squash=squashed_entries(dict(preprocess.get("squash") or {})),
                              ignore=ignored_entries(list(preprocess.get("ignore") or ())))
    actions = action_stats(framed) if preprocess.get("standardize_actions", True) else None
    parts = [hole_frame, DatasetNorm(stats, actions)]
    if not spec.skill_conditioned:
        parts.insert(0, ConstantSkill())
    return Compose(*parts), {"frame": frame, "observation_stats": stats, "action_stats": actions}


def env_transform(record: Mapping) -> Compose:
    """The transform of the env a policy trained with ``record`` (:func:`data_transform`) acts on."""
    return Compose(HoleFrame(record["frame"]), DatasetNorm(record["observation_stats"], record["action_stats"]))
