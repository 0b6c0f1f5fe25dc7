"""Every method of the paper's tables, trained on the same dataset and deployed as one policy type.

:data:`METHODS` names them; :func:`train_method` trains one learned method on flat dataset steps
(the TorchRL offline :class:`~torchrl.trainers.Trainer` of :mod:`torchrl_test.trainers`, context
windows of :class:`~torchrl_test.trainers.ContextWindows`) and writes a checkpoint that
:func:`load_policy` turns back into a :class:`~torchrl_test.evaluation.HierarchicalPolicy`
(loaded with ``weights_only=True``; another observation layout than the env's is refused). Its
two halves serve any other training loop (``recipes/train_test.py``): :func:`preprocess_steps`
gives the steps a method trains on, :func:`write_policy_checkpoint` writes what it learned.

- ``test``: TEST (STM + TEPO heads on the tactile skill transformer), STM switching;
- ``test_wo_tepo``: the same without the tactile modality (skill structure kept);
- ``test_wo_stm``: the same transformer trained with no skill information (constant skill token,
  no STM loss): one goal-conditioned policy over the whole horizon;
- ``lstm_gmm``: robomimic BC-RNN-GMM (2-layer LSTM, 5 modes, sequence length 10);
- ``bc_gsa``: k-means state abstraction + per-abstract-state BC policies;
- ``heuristic``: the data-collecting heuristic with privileged state and skill labels
  (:class:`~torchrl_test.data.heuristics.HeuristicPolicy`, not trained).

Examples:
    >>> import tempfile
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> steps = synthetic_trajectories(4, seed=0)
    >>> path = tempfile.mkdtemp() + "/lstm.pt"
    >>> _ = train_method("lstm_gmm", steps, path, num_batches=2, batch_size=4, model={"hidden_size": 16})
    >>> type(load_policy(path)).__name__
    'HierarchicalPolicy'
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_test._atomic import write_atomically
from torchrl_test.evaluation.normalization import (
    DEFAULT_IGNORE,
    DEFAULT_SQUASH,
    ObservationNormalizer,
    action_stats,
    observation_stats,
    standardize,
)
from torchrl_test.evaluation.policy import HierarchicalPolicy
from torchrl_test.modules import TESTModel
from torchrl_test.modules.baselines import GSAPolicyNet, LSTMGMMNet, observation_shapes
from torchrl_test.objectives import TESTLoss
from torchrl_test.objectives.behavior_cloning import BCLoss
from torchrl_test.trainers import ContextWindows, WeightAveragingHook, make_offline_trainer
from torchrl_test.transforms.hole_frame import (
    HoleFrameActor,
    check_frame,
    to_hole_frame,
    world_skills_of,
)

__all__ = ["METHODS", "LEARNED_METHODS", "POLICY_CHECKPOINT_FORMAT", "ActorEnsemble", "LayoutError", "check_layout",
           "check_method", "deployed_actor", "deployed_policy", "env_layout", "frame_of", "load_policy", "policy_kwargs_of",
           "preprocess_steps", "read_checkpoint", "target_return_of", "train_method", "write_policy_checkpoint"]

#: method -> label in the paper's tables, in the tables' row order.
METHODS = {
    "bc_gsa": "BC+GSA",
    "lstm_gmm": "LSTM+GMM",
    "test_wo_stm": "TEST w/o STM",
    "test_wo_tepo": "TEST w/o TEPO",
    "test": "TEST (Ours)",
    "heuristic": "Heuristic Policy",
}
LEARNED_METHODS = tuple(m for m in METHODS if m != "heuristic")
POLICY_CHECKPOINT_FORMAT = "torchrl_test.policy_checkpoint"
_TEST_DEFAULTS = dict(embed_dim=64, num_layers=2, num_heads=4, dropout=0.1, ensemble_size=5, modality_dropout=0.1,
                      skill_heads=True)


class LayoutError(ValueError):
    """A checkpoint's observation layout differs from the env's."""


def check_method(method: str) -> str:
    """``method`` if it is one of :data:`METHODS`, else a ``ValueError`` listing them."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known methods: {list(METHODS)}")
    return method


def target_return_of(steps: TensorDictBase, quantile: float = 0.9) -> float:
    """The ``quantile`` of the dataset's episode returns (reward-to-go at each episode's first step)."""
    first = steps.get("timestep").reshape(-1) == 0
    returns = steps.get("return_to_go").reshape(-1)[first]
    if returns.numel() == 0:
        raise ValueError("the steps hold no episode start (timestep 0)")
    return float(torch.quantile(returns.float(), quantile))


def _modalities(method: str, model: Mapping) -> list[str]:
    modalities = list(model.get("modalities", ("proprio", "vision", "tactile")))
    if method == "test_wo_tepo":
        modalities = [m for m in modalities if m != "tactile"]
    return modalities


def policy_kwargs_of(method: str) -> dict:
    """The :class:`HierarchicalPolicy` arguments ``method`` deploys with: the TEST variants with a
    skill transition model switch skills by it and condition their policy on the skill; the others
    follow the skill chain unconditioned."""
    if check_method(method) in ("test", "test_wo_tepo"):
        return dict(skill_source="stm", condition_on_skill=True)
    return dict(skill_source="chain", condition_on_skill=False)


def frame_of(method: str, frame: str) -> str:
    """The frame ``method`` reads when trained with ``frame``: ``"skill"`` (each skill its own:
    :data:`~torchrl_test.transforms.hole_frame.WORLD_FRAME_SKILLS` in the world's) needs the skill
    of every step, so a method that is not conditioned on a skill reads the hole's frame at every
    step, the frame of every skill but the pick."""
    if check_frame(frame) == "skill" and not policy_kwargs_of(method)["condition_on_skill"]:
        return "hole"
    return frame


def _build(method: str, example: TensorDictBase, build: Mapping, context_length: int, seed: int, beta: float = 0.0):
    """(network, actor for the loss, loss) of a learned method.

    ``beta`` is the beta-NLL weight of the methods with a diagonal Gaussian policy (the TEST
    variants and BC+GSA); LSTM+GMM keeps its mixture's plain likelihood. A TEST build may name the
    actor's ``distribution`` (:meth:`~torchrl_test.modules.TESTModel.make_actor`; default normal).
    """
    kwargs = dict(build)
    modalities = kwargs.pop("modalities")
    if method.startswith("test"):
        kwargs = {**_TEST_DEFAULTS, **kwargs}
        distribution = kwargs.pop("distribution", "normal")
        net = TESTModel.from_example(example, modalities=modalities, context_length=context_length, seed=seed, **kwargs)
        loss = TESTLoss(net.make_actor(distribution, ensemble=True), stm_coef=0.0 if method == "test_wo_stm" else 1.0,
                        beta=beta)
        return net, net.make_actor(distribution), loss
    if method == "lstm_gmm":
        net = LSTMGMMNet.from_example(example, modalities=modalities, seed=seed, **kwargs)
    elif method == "bc_gsa":
        net = GSAPolicyNet.from_example(example, modalities=modalities, seed=seed, **kwargs)
    else:
        raise ValueError(f"method {method!r} is not trained (learned methods: {list(LEARNED_METHODS)})")
    actor = net.make_actor()
    return net, actor, BCLoss(actor, beta=beta if method == "bc_gsa" else 0.0)


def preprocess_steps(method: str, steps: TensorDictBase, modalities, *, frame: str = "skill",
                     squash: Mapping | None = DEFAULT_SQUASH, ignore: Mapping | None = DEFAULT_IGNORE,
                     standardize_actions: bool = True) -> tuple[TensorDictBase, dict]:
    """The flat ``[N]`` steps ``method`` trains on, and the preprocessing its policy checkpoint records.

    ``test_wo_stm``'s skill labels are zeroed (no skill information reaches its network or loss);
    with ``frame="hole"`` observations and actions are read in the hole's frame
    (:func:`~torchrl_test.transforms.to_hole_frame`), with ``"skill"`` (default) each step in its
    skill's (:func:`frame_of`: the hole's for a method without skills); the ``modalities`` are squashed and
    standardized (:func:`observation_stats`; ``squash`` and ``ignore`` entries of other modalities
    are skipped) and, with ``standardize_actions``, the actions too (:func:`action_stats`). The
    preprocessing, ``{"frame", "observation_stats", "action_stats"}``, goes to
    :func:`write_policy_checkpoint`; :func:`load_policy` applies it at deployment. ``steps`` is
    not modified.

    Examples:
        >>> from torchrl_test.data.synthetic import synthetic_trajectories
        >>> steps, preprocessing = preprocess_steps("test", synthetic_trajectories(2, seed=0), ["proprio", "vision"])
        >>> sorted(preprocessing), sorted(preprocessing["observation_stats"])
        (['action_stats', 'frame', 'observation_stats'], ['proprio', 'vision'])
        >>> round(float(steps["action"][:, 0].std()), 3)
        1.0
    """
    frame = frame_of(check_method(method), frame)
    if steps.batch_dims != 1:
        raise ValueError(f"{method} trains on flat [N] steps, got batch size {tuple(steps.batch_size)}")
    modalities = list(modalities)
    if method == "test_wo_stm":
        steps = steps.clone(False)
        steps.set("skill", torch.zeros_like(steps.get("skill")))
        steps.set("next_skill", torch.zeros_like(steps.get("next_skill")))
    if frame != "world":
        steps = to_hole_frame(steps, world_skills=world_skills_of(frame))
    squash, ignore = ({m: v for m, v in (spec or {}).items() if m in modalities} for spec in (squash, ignore))
    stats = observation_stats(steps, modalities, squash=squash, ignore=ignore)
    actions = action_stats(steps) if standardize_actions else None
    steps = standardize(steps, stats, actions)
    return steps, {"frame": frame, "observation_stats": stats, "action_stats": actions}


def write_policy_checkpoint(path: str | Path, method: str, net: torch.nn.Module, steps: TensorDictBase, *,
                            preprocessing: Mapping, build: Mapping, context_length: int, seed: int,
                            target_quantile: float = 0.9, train: Mapping | None = None,
                            dataset_schema: int | None = None) -> Path:
    """Write ``net`` (built from ``build``, trained on ``steps`` from :func:`preprocess_steps`) as the
    policy checkpoint :func:`load_policy` reads; atomically, so an interrupted write leaves no file.

    ``build`` holds the network's keyword arguments and ``modalities``, as :func:`train_method`
    takes them (``model``): :func:`load_policy` rebuilds the network from it, so it must name every
    argument the network was built with. The target return is the ``target_quantile`` of the
    steps' episode returns; ``train`` is recorded as it is (run length, losses, timing);
    ``dataset_schema`` lets :func:`load_policy` refuse the checkpoint once the cell's observations
    mean something else. Returns ``path``.
    """
    build = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in build.items()}
    checkpoint = {
        "format": POLICY_CHECKPOINT_FORMAT,
        "version": 1,
        "method": check_method(method),
        "seed": int(seed),
        "layout": {m: list(s) for m, s in observation_shapes(steps[:2], build["modalities"]).items()},
        "build": build,
        "context_length": int(context_length),
        "target_return": target_return_of(steps, target_quantile),
        "policy": policy_kwargs_of(method),
        "train": dict(train or {}),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "observation_stats": preprocessing["observation_stats"],
        "dataset_schema": dataset_schema,
        "frame": preprocessing["frame"],
        "action_stats": preprocessing["action_stats"],
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, lambda tmp: torch.save(checkpoint, tmp))
    return path


def train_method(method: str, steps: TensorDictBase, path: str | Path, *, seed: int = 0, num_batches: int = 1000,
                 batch_size: int = 32, context_length: int = 10, lr: float = 3e-4, warmup_steps: int = 50,
                 model: Mapping | None = None, target_quantile: float = 0.9, beta: float = 0.5,
                 progress: bool = False, dataset_schema: int | None = None,
                 squash: Mapping | None = DEFAULT_SQUASH, ignore: Mapping | None = DEFAULT_IGNORE,
                 frame: str = "skill", standardize_actions: bool = True, ema_decay: float | None = None,
                 history_dropout: float = 0.0) -> Path:
    """Train ``method`` on flat ``[N]`` dataset ``steps`` and write its policy checkpoint to ``path``.

    ``model`` holds the network's keyword arguments (TEST: ``embed_dim``, ``num_layers``, ...;
    LSTM+GMM: ``hidden_size``, ``num_layers``, ``num_modes``; BC+GSA: ``num_clusters``, ``hidden``)
    and ``modalities``. ``beta`` is the beta-NLL weight of the diagonal-Gaussian policies (see
    :class:`~torchrl_test.objectives.TEPOLoss`: with the plain likelihood the cell's small, hard
    dimensions, such as the pick's sideways approach, are never fitted). ``dataset_schema`` (the
    dataset's schema version, recorded in the checkpoint) lets :func:`load_policy` refuse the
    checkpoint once the cell's observations mean something else. ``squash``: per-element squashing
    of observation entries before standardization (:data:`DEFAULT_SQUASH`, for every method
    alike; None: none; modalities a method does not read are skipped); ``ignore``: the entries no
    method reads (:data:`DEFAULT_IGNORE`; None: none); ``frame``: ``"skill"`` (default) trains
    on observations and actions read in each skill's frame (:func:`frame_of`: the pick's in the
    world's, the others in the hole's, :func:`~torchrl_test.transforms.to_hole_frame`; the
    checkpoint records it and :func:`load_policy` deploys it so), ``"hole"`` on every step in the
    hole's, ``"world"`` on the cell's own; ``standardize_actions``
    (default True): train on actions standardized per dimension (:func:`action_stats`, recorded
    in the checkpoint); ``ema_decay``: the checkpoint holds an exponential moving average of the
    weights with this decay (:class:`~torchrl_test.trainers.WeightAveragingHook`; None: the last
    weights); ``history_dropout``: the share of training windows whose history is cut to a random
    length (:class:`~torchrl_test.trainers.ContextWindows`). Same ``seed``, same weights and
    batches. Returns ``path``.
    """
    model = dict(model or {})
    build = {**model, "modalities": _modalities(method, model)}
    steps, preprocessing = preprocess_steps(method, steps, build["modalities"], frame=frame, squash=squash,
                                            ignore=ignore, standardize_actions=standardize_actions)
    torch.manual_seed(seed)
    net, _, loss = _build(method, steps[:2], build, context_length, seed, beta)
    if isinstance(net, GSAPolicyNet):
        net.fit_abstraction(steps, seed=seed)
    windows = ContextWindows(steps, context_length, batch_size, history_dropout=history_dropout)
    start = time.perf_counter()
    trainer = make_offline_trainer(loss, windows, num_batches=num_batches, lr=lr, warmup_steps=warmup_steps,
                                   progress_bar=progress, seed=seed, log_interval=max(1, num_batches))
    averaging = WeightAveragingHook(net, ema_decay) if ema_decay is not None else None
    if averaging is not None:
        averaging.register(trainer)
    trainer.train()
    if averaging is not None:
        averaging.copy_to()
    seconds = time.perf_counter() - start
    net.eval()
    with torch.no_grad():
        probe = windows.sample(min(256, len(windows)))
        final = {k: float(v) for k, v in loss(probe).items() if v.numel() == 1}
    train = {"num_batches": int(num_batches), "batch_size": int(batch_size), "beta": float(beta),
             "ema_decay": ema_decay, "history_dropout": float(history_dropout), "seconds": seconds, "final": final}
    return write_policy_checkpoint(path, method, net, steps, preprocessing=preprocessing, build=build,
                                   context_length=context_length, seed=seed, target_quantile=target_quantile,
                                   train=train, dataset_schema=dataset_schema)


def read_checkpoint(path: str | Path) -> dict:
    """The policy checkpoint at ``path`` (``weights_only=True``), checked for format and method."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy checkpoint at {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != POLICY_CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a policy checkpoint of torchrl_test.evaluation (format {POLICY_CHECKPOINT_FORMAT!r})")
    check_method(ckpt["method"])
    return ckpt


def env_layout(env) -> dict[str, list[int]]:
    """Modality -> per-step shape of an env's ``("observation", ...)`` spec."""
    spec = env.observation_spec["observation"]
    return {k: list(spec[k].shape[env.batch_dims if hasattr(env, "batch_dims") else 0:]) for k in spec.keys()}


def check_layout(checkpoint_layout: Mapping, layout: Mapping, source: str = "checkpoint") -> None:
    """Raise :class:`LayoutError` unless every modality of the checkpoint has the same shape in ``layout``."""
    for name, shape in checkpoint_layout.items():
        if name not in layout:
            raise LayoutError(f"the {source} was trained on modality {name!r}, which the env does not observe "
                              f"(env observations: {dict(layout)})")
        if list(layout[name]) != list(shape):
            raise LayoutError(f"the {source} was trained on observation layout {dict(checkpoint_layout)}; the env "
                              f"gives {name!r} with shape {list(layout[name])} instead of {list(shape)}")


def _checkpoint_actor(path: str | Path, env=None) -> tuple[TensorDictModuleBase, dict]:
    """The deployed actor of one checkpoint (:func:`deployed_actor`) and the checkpoint."""
    ckpt = read_checkpoint(path)
    from torchrl_test.data.dataset import SCHEMA_VERSION

    schema = ckpt.get("dataset_schema")
    if schema is not None and schema != SCHEMA_VERSION:
        raise LayoutError(f"checkpoint {path} was trained on a dataset of schema version {schema}; the cell's "
                          f"observations now follow version {SCHEMA_VERSION} (their meaning changed): retrain it")
    if env is not None:
        check_layout(ckpt["layout"], env_layout(env), source=f"checkpoint {path}")
    example_fields = {("observation", m): torch.zeros(2, *s) for m, s in ckpt["layout"].items()}
    from tensordict import TensorDict

    from torchrl_test.envs.task import ACTION_DIM

    example = TensorDict({**example_fields, "action": torch.zeros(2, ACTION_DIM)}, batch_size=[2])
    net, actor, _ = _build(ckpt["method"], example, ckpt["build"], ckpt["context_length"], ckpt["seed"])
    net.load_state_dict(ckpt["state_dict"])
    net.eval()
    preprocessing = {k: ckpt.get(k) for k in ("observation_stats", "action_stats")}
    preprocessing["frame"] = ckpt.get("frame", "world")  # checkpoints before the option: world
    return deployed_actor(actor, preprocessing), ckpt


def load_policy(path: str | Path | Sequence[str | Path], *, env=None, target_return: float | None = None,
                record_keys=()) -> HierarchicalPolicy:
    """The :class:`HierarchicalPolicy` of a checkpoint written by :func:`train_method`.

    A list of checkpoints (e.g. the seeds of one method) deploys as one policy over their
    :class:`ActorEnsemble`; they must agree on the context length, the policy's arguments and
    the observation layout, and the target return is the mean of theirs. With ``env`` given, its
    observation layout must match the checkpoint's (else :class:`LayoutError`). ``target_return``
    overrides the checkpoint's; ``record_keys`` are actor outputs copied to the env's tensordict
    at each step (e.g. ``["hidden"]`` for the t-SNE; of the first checkpoint in an ensemble).
    """
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    if not paths:
        raise ValueError("load_policy needs a checkpoint path (or a non-empty list of them)")
    loaded = [_checkpoint_actor(p, env) for p in paths]
    first = loaded[0][1]
    for p, (_, ckpt) in zip(paths[1:], loaded[1:], strict=True):
        for field in ("context_length", "policy", "layout"):
            if ckpt[field] != first[field]:
                raise ValueError(f"checkpoint {p} has {field} {ckpt[field]!r}, {paths[0]} {first[field]!r}: the "
                                 "checkpoints of an ensemble must deploy alike")
    actor = loaded[0][0] if len(loaded) == 1 else ActorEnsemble([a for a, _ in loaded])
    if target_return is None:
        target_return = sum(ckpt["target_return"] for _, ckpt in loaded) / len(loaded)
    return _hierarchical(actor, context_length=first["context_length"], target_return=float(target_return),
                         modalities=list(first["layout"]), record_keys=record_keys, **first["policy"])


def deployed_actor(actor: TensorDictModuleBase, preprocessing: Mapping) -> TensorDictModuleBase:
    """``actor``, a network trained on steps of :func:`preprocess_steps` with this
    ``preprocessing``, behind it: the result reads the cell's world-frame, raw observations and
    writes the cell's actions."""
    if preprocessing.get("observation_stats") or preprocessing.get("action_stats"):
        actor = ObservationNormalizer(actor, preprocessing.get("observation_stats") or {},
                                      action_stats=preprocessing.get("action_stats"))
    frame = check_frame(preprocessing["frame"])
    if frame != "world":
        actor = HoleFrameActor(actor, world_skills=world_skills_of(frame))
    return actor


def deployed_policy(actor: TensorDictModuleBase, preprocessing: Mapping, *, context_length: int, target_return: float,
                    modalities, record_keys=(), **policy_kwargs) -> HierarchicalPolicy:
    """The :class:`HierarchicalPolicy` over :func:`deployed_actor` of ``actor``.
    ``policy_kwargs``: :func:`policy_kwargs_of`."""
    return _hierarchical(deployed_actor(actor, preprocessing), context_length=context_length,
                         target_return=target_return, modalities=modalities, record_keys=record_keys, **policy_kwargs)


def _hierarchical(actor, *, context_length: int, target_return: float, modalities, record_keys=(),
                  **policy_kwargs) -> HierarchicalPolicy:
    if not math.isfinite(target_return):
        raise ValueError(f"target return {target_return} is not finite")
    return HierarchicalPolicy(actor, context_length=context_length, target_return=float(target_return),
                              observation_keys=[("observation", m) for m in modalities], record_keys=record_keys,
                              **policy_kwargs)


class ActorEnsemble(TensorDictModuleBase):
    """Several deployed actors acting as one: the mean of their actions and, where every member
    writes skill logits, the log of the mean of their skill probabilities.

    The members read the same input (each its own shallow copy); the other outputs (embeddings)
    are the first member's. :func:`load_policy` builds one from a list of checkpoints, such as the
    training seeds of one method: a deep ensemble over independently trained networks, where
    TEPO's heads share one encoder.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> members = [TensorDictModule(lambda x, c=c: x + c, in_keys=["x"], out_keys=["action"]) for c in (0.0, 2.0)]
        >>> ActorEnsemble(members)(TensorDict({"x": torch.zeros(1, 2)}, [1]))["action"].tolist()
        [[1.0, 1.0]]
    """

    def __init__(self, actors: Sequence[TensorDictModuleBase], *, action_key: NestedKey = "action",
                 skill_logits_key: NestedKey = "skill_logits") -> None:
        super().__init__()
        if len(actors) < 1:
            raise ValueError("ActorEnsemble needs at least one actor")
        self.actors = torch.nn.ModuleList(actors)
        self.action_key, self.skill_logits_key = action_key, skill_logits_key
        self.in_keys = list(dict.fromkeys(k for a in actors for k in a.in_keys))
        self.out_keys = list(actors[0].out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        outs = [actor(tensordict.copy()) for actor in self.actors]
        out = outs[0]
        out.set(self.action_key, torch.stack([o.get(self.action_key) for o in outs]).mean(0))
        logits = [o.get(self.skill_logits_key, None) for o in outs]
        if all(x is not None for x in logits):
            log_p = torch.stack([x.log_softmax(-1) for x in logits])
            out.set(self.skill_logits_key, log_p.logsumexp(0) - math.log(len(logits)))
        return out
