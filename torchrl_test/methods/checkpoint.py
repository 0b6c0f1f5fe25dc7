"""Policy checkpoints: what a trained method writes and :func:`load_policy` deploys.

A policy checkpoint (``torch.save`` of plain containers and tensors, read with
``weights_only=True``) holds the method, the network's build arguments and weights, the
observation layout it was trained on, its preprocessing record
(:func:`~torchrl_test.methods.data_transform`), the target return and the policy's arguments.
:func:`load_policy` rebuilds the network and returns a
:class:`~torchrl_test.modules.HierarchicalPolicy` whose ``env_transform`` is the frame and
standardization it was trained with (:func:`~torchrl_test.methods.env_transform`).

Examples:
    >>> import tempfile
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.methods import train_method
    >>> config = {"data": {"context_length": 4, "batch_size": 4}, "train": {"num_batches": 2},
    ...           "models": {"lstm_gmm": {"hidden_size": 16}}}
    >>> path = train_method("lstm_gmm", synthetic_trajectories(4, seed=0), tempfile.mkdtemp() + "/lstm.pt", config)
    >>> policy = load_policy(path)
    >>> type(policy).__name__, [type(t).__name__ for t in policy.env_transform]
    ('HierarchicalPolicy', ['HoleFrame', 'DatasetNorm'])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_test._atomic import save_torch_atomically
from torchrl_test.data.dataset import SCHEMA_VERSION
from torchrl_test.envs.observations import ACTION_DIM
from torchrl_test.methods.preprocessing import env_transform
from torchrl_test.methods.pretrained import resolve_checkpoint
from torchrl_test.methods.registry import get_method
from torchrl_test.modules import ActorEnsemble, HierarchicalPolicy, target_returns
from torchrl_test.modules.skill_transformer import observation_shapes

__all__ = ["POLICY_CHECKPOINT_FORMAT", "POLICY_CHECKPOINT_VERSION", "LayoutError", "check_layout", "env_layout",
           "load_policy", "make_policy", "read_checkpoint", "write_policy_checkpoint"]

POLICY_CHECKPOINT_FORMAT = "torchrl_test.policy_checkpoint"
#: Checkpoints of another version deployed their preprocessing or their return conditioning
#: otherwise (3: ``R_0`` per skill, restarting at every skill switch): they are refused.
POLICY_CHECKPOINT_VERSION = 3


class LayoutError(ValueError):
    """A checkpoint's observation layout or dataset schema differs from what it is deployed on."""


def write_policy_checkpoint(path: str | Path, method: str, net: nn.Module, example: TensorDictBase, *,
                            preprocessing: Mapping, build: Mapping, context_length: int, seed: int,
                            target_return: float | Sequence[float], return_quantiles: Mapping | None = None,
                            train: Mapping | None = None, dataset_schema: int | None = None) -> Path:
    """Write ``net`` as the policy checkpoint :func:`load_policy` reads; atomically, so an
    interrupted write leaves no file.

    ``example`` (preprocessed steps) gives the observation layout; ``build`` holds every keyword
    argument the network was built with, ``modalities`` included; ``preprocessing`` is the record
    of :func:`~torchrl_test.methods.data_transform`; ``target_return`` is ``R_0`` (one number or one
    per skill), ``return_quantiles`` the ``R_0`` of other quantiles of the dataset's segment returns
    (``{str(q): per-skill values}``, for :func:`load_policy`'s ``target_quantile``); ``train`` is
    recorded as it is (run length, losses; no wall-clock time, so the same run gives the same
    bytes); ``dataset_schema`` lets :func:`load_policy` refuse the checkpoint once the cell's
    observations mean something else. Returns ``path``.
    """
    spec = get_method(method)
    target_return = target_returns(target_return).tolist()
    return_quantiles = {str(q): target_returns(v).tolist() for q, v in (return_quantiles or {}).items()}
    build = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in build.items()}
    checkpoint = {
        "format": POLICY_CHECKPOINT_FORMAT,
        "version": POLICY_CHECKPOINT_VERSION,
        "method": spec.name,
        "seed": int(seed),
        "layout": {m: list(s) for m, s in observation_shapes(example[:2], build["modalities"]).items()},
        "build": build,
        "context_length": int(context_length),
        "target_return": target_return,
        "return_quantiles": return_quantiles,
        "policy": spec.policy_kwargs,
        "preprocessing": {"frame": preprocessing["frame"], "observation_stats": preprocessing["observation_stats"],
                          "action_stats": preprocessing["action_stats"]},
        "train": dict(train or {}),
        "dataset_schema": dataset_schema,
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch_atomically(path, checkpoint)
    return path


def read_checkpoint(path: str | Path) -> dict:
    """The policy checkpoint at ``path`` (``weights_only=True``), checked for format, version and
    method; ``"pretrained:<name>"`` reads a policy shipped with the package
    (:func:`~torchrl_test.methods.pretrained.resolve_checkpoint`)."""
    path = resolve_checkpoint(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated file, a refused pickle: name the file
        raise ValueError(f"{path} cannot be read as a policy checkpoint: {err}") from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != POLICY_CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a policy checkpoint of torchrl_test (format {POLICY_CHECKPOINT_FORMAT!r})")
    if ckpt.get("version") != POLICY_CHECKPOINT_VERSION:
        raise LayoutError(f"{path} is a policy checkpoint of version {ckpt.get('version')}; this release deploys "
                          f"version {POLICY_CHECKPOINT_VERSION}: retrain it (python -m recipes.train)")
    get_method(ckpt["method"])
    schema = ckpt.get("dataset_schema")
    if schema is not None and schema != SCHEMA_VERSION:
        raise LayoutError(f"checkpoint {path} was trained on a dataset of schema version {schema}; the cell's "
                          f"observations now follow version {SCHEMA_VERSION} (their meaning changed): retrain it")
    return ckpt


def env_layout(env) -> dict[str, list[int]]:
    """Modality -> per-step shape of an env's ``("observation", ...)`` spec."""
    spec = env.observation_spec["observation"]
    return {k: list(spec[k].shape[env.batch_dims:]) for k in spec.keys()}


def check_layout(checkpoint_layout: Mapping, layout: Mapping, source: str = "checkpoint") -> None:
    """Raise :class:`LayoutError` unless every modality of the checkpoint has the same shape in ``layout``."""
    for name, shape in checkpoint_layout.items():
        if name not in layout:
            raise LayoutError(f"the {source} was trained on modality {name!r}, which the env does not observe "
                              f"(env observations: {dict(layout)})")
        if list(layout[name]) != list(shape):
            raise LayoutError(f"the {source} was trained on observation layout {dict(checkpoint_layout)}; the env "
                              f"gives {name!r} with shape {list(layout[name])} instead of {list(shape)}")


def _actor(ckpt: Mapping, path: str | Path) -> nn.Module:
    """The acting actor of the checkpoint read from ``path``, its network's weights loaded."""
    spec = get_method(ckpt["method"])
    fields = {("observation", m): torch.zeros(2, *s) for m, s in ckpt["layout"].items()}
    example = TensorDict({**fields, "action": torch.zeros(2, ACTION_DIM)}, batch_size=[2])
    try:
        net, actor, _ = spec.build(example, ckpt["build"], ckpt["context_length"], ckpt["seed"], {})
        net.load_state_dict(ckpt["state_dict"])
    except (RuntimeError, TypeError, ValueError, KeyError) as err:  # weights of another shape, a changed build
        raise ValueError(f"{path}: its weights do not fit the {spec.name!r} network its build record describes "
                         f"({type(err).__name__}: {' '.join(str(err).split())[:400]})") from err
    net.eval()
    return actor


def _same_preprocessing(a: Mapping, b: Mapping) -> bool:
    def flat(record):
        return TensorDict({"o": {m: dict(s) for m, s in record["observation_stats"].items()},
                           **({"a": dict(record["action_stats"])} if record["action_stats"] is not None else {})})

    if a["frame"] != b["frame"] or (a["action_stats"] is None) != (b["action_stats"] is None):
        return False
    fa, fb = flat(a), flat(b)
    return set(fa.keys(True, True)) == set(fb.keys(True, True)) and all(
        torch.equal(fa[k], fb[k]) for k in fa.keys(True, True))


def load_policy(path: str | Path | Sequence[str | Path], *, env=None,
                target_return: float | Sequence[float] | None = None, target_quantile: float | None = None,
                hold_return: bool | None = None, record_keys=()) -> HierarchicalPolicy:
    """The :class:`~torchrl_test.modules.HierarchicalPolicy` of a checkpoint (a path, or
    ``"pretrained:<name>"`` for a policy shipped with the package, e.g. ``"pretrained:test"``).

    A list of checkpoints (e.g. the seeds of one method) deploys as one policy over their
    :class:`~torchrl_test.modules.ActorEnsemble`; they must agree on the context length, the
    policy's arguments, the observation layout and the preprocessing, and the target return is
    the mean of theirs. With ``env`` given, its observation layout must match the checkpoint's
    (else :class:`LayoutError`). ``target_return`` (one number or one per skill) overrides the
    checkpoint's ``R_0``; ``target_quantile`` picks the ``R_0`` of another quantile of the dataset's
    segment returns among those the checkpoint records; ``hold_return`` (default: the method's)
    holds the return input at ``R_0``; ``record_keys``
    are actor outputs copied to the env's tensordict at each step (e.g. ``["hidden"]``; of the
    first checkpoint in an ensemble). The policy acts on an env transformed by its
    ``env_transform`` (``TransformedEnv(env, policy.env_transform.clone())``).
    """
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    if not paths:
        raise ValueError("load_policy needs a checkpoint path (or a non-empty list of them)")
    checkpoints = [read_checkpoint(p) for p in paths]
    first = checkpoints[0]
    for p, ckpt in zip(paths, checkpoints, strict=True):
        if env is not None:
            check_layout(ckpt["layout"], env_layout(env), source=f"checkpoint {p}")
        for key in ("context_length", "policy", "layout"):
            if ckpt[key] != first[key]:
                raise ValueError(f"checkpoint {p} has {key} {ckpt[key]!r}, {paths[0]} {first[key]!r}: the "
                                 "checkpoints of an ensemble must deploy alike")
        if not _same_preprocessing(ckpt["preprocessing"], first["preprocessing"]):
            raise ValueError(f"checkpoint {p} was preprocessed otherwise than {paths[0]} (frame or statistics): the "
                             "checkpoints of an ensemble must be trained on the same data")
    actors = [_actor(ckpt, p) for ckpt, p in zip(checkpoints, paths, strict=True)]
    actor = actors[0] if len(actors) == 1 else ActorEnsemble(actors)
    if target_return is not None and target_quantile is not None:
        raise ValueError("load_policy: pass target_return or target_quantile, not both")
    if target_quantile is not None:
        key = str(float(target_quantile))
        for p, ckpt in zip(paths, checkpoints, strict=True):
            if key not in ckpt["return_quantiles"]:
                raise ValueError(f"checkpoint {p} records the returns of quantiles {sorted(ckpt['return_quantiles'])}, "
                                 f"not {key}; pass target_return= instead")
        target_return = torch.stack([target_returns(c["return_quantiles"][key]) for c in checkpoints]).mean(0).tolist()
    if target_return is None:
        target_return = torch.stack([target_returns(c["target_return"]) for c in checkpoints]).mean(0).tolist()
    return make_policy(first["method"], actor, first["preprocessing"], context_length=first["context_length"],
                       target_return=target_return, modalities=list(first["layout"]), record_keys=record_keys,
                       hold_return=hold_return)


def make_policy(method: str, actor: nn.Module, preprocessing: Mapping, *, context_length: int,
                target_return: float | Sequence[float], modalities, record_keys=(),
                hold_return: bool | None = None) -> HierarchicalPolicy:
    """The :class:`~torchrl_test.modules.HierarchicalPolicy` of ``method`` over ``actor`` (trained on
    data preprocessed as ``preprocessing`` records), acting on an env with its ``env_transform``;
    ``hold_return`` overrides the method's (:attr:`MethodSpec.policy_kwargs`)."""
    kwargs = get_method(method).policy_kwargs
    if hold_return is not None:
        kwargs["hold_return"] = bool(hold_return)
    return HierarchicalPolicy(actor, context_length=context_length, target_return=target_returns(target_return),
                              action_dim=ACTION_DIM,
                              observation_keys=[("observation", m) for m in modalities], record_keys=record_keys,
                              env_transform=env_transform(preprocessing), **kwargs)
