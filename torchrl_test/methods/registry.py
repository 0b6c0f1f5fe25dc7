"""Every method of the paper's tables as one :class:`MethodSpec`: what it builds, reads and deploys as.

:data:`METHODS` holds them in the tables' row order:

- ``bc_gsa``: k-means state abstraction + per-abstract-state BC policies (BC+GSA);
- ``lstm_gmm``: robomimic BC-RNN-GMM (2-layer LSTM, 5 modes, sequence length 10);
- ``test_wo_stm``: TEST's transformer trained with no skill information (constant skill
  labels, no STM loss): one goal-conditioned policy over the whole horizon;
- ``test_wo_tepo``: TEST without the tactile modality (skill structure kept);
- ``test``: TEST (STM + TEPO heads on the tactile skill transformer), STM switching, trained on
  the dataset and its hindsight-relabeled copy (the training configuration's ``data.relabel``);
- ``test_wo_relabel``: TEST trained on the dataset alone (no relabeled copy);
- ``filtered_bc``: filtered behaviour cloning, the control of a return-conditioned sequence
  model: TEST's network and skill structure trained on the top 10% of each skill's segments by
  return, its return input held at 0 in training and deployment;
- ``heuristic``: the data-collecting demonstrator with privileged state and skill labels
  (:class:`~torchrl_test.data.heuristics.HeuristicPolicy`, not trained).

Every other module asks a spec, never compares a method's name.

Examples:
    >>> get_method("test_wo_tepo").modalities(["proprio", "vision", "tactile"])
    ['proprio', 'vision']
    >>> get_method("test_wo_stm").frame("skill"), get_method("test").frame("skill")
    ('hole', 'skill')
    >>> [m.name for m in METHODS.values() if not m.learned]
    ['heuristic']
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from tensordict import TensorDictBase
from torch import nn

from torchrl_test.modules import GSAPolicyNet, LSTMGMMNet, TESTModel
from torchrl_test.objectives import TESTLoss
from torchrl_test.objectives.behavior_cloning import BCLoss
from torchrl_test.transforms import check_frame

__all__ = ["LEARNED_METHODS", "METHODS", "MethodSpec", "get_method"]

#: ``(example, model kwargs, context_length, seed, loss kwargs) -> (network, acting actor, loss)``.
Builder = Callable[[TensorDictBase, Mapping, int, int, Mapping], tuple[nn.Module, nn.Module, nn.Module]]


@dataclass(frozen=True)
class MethodSpec:
    """One method of the tables.

    Attributes:
        name: its key (``METHODS``, checkpoints, result files).
        label: its row label in the paper's tables.
        build: the builder of its network, acting actor and loss (:data:`Builder`); None for a
            method that is not trained (the heuristic).
        skill_transitions: it switches skills by its own skill transition model (else along the
            canonical chain, :data:`~torchrl_test.modules.SKILL_CHAIN`).
        skill_conditioned: its network reads each step's skill label (else the labels are held
            constant in training, :class:`~torchrl_test.transforms.ConstantSkill`, and at
            deployment).
        drop_modalities: observation modalities it never reads.
        fit: fitted on the preprocessed flat steps before training (``fit(net, steps, seed)``).
        return_conditioned: its network reads the reward-to-go (its builder then takes the
            network's ``rtg_scale``, one over the dataset's reward-to-go spread unless the model
            configuration sets it); else the entry is held at 0 in training and deployment.
        relabel: trained on the dataset and its hindsight-relabeled copies (when the training
            configuration asks for relabeling; a method that does not read the reward-to-go
            never sees the relabeled rewards, and is trained on the dataset alone).
        top_segments: trained on this share of each skill's segments, those of the highest
            returns (None: every segment).
    """

    name: str
    label: str
    build: Builder | None = None
    skill_transitions: bool = False
    skill_conditioned: bool = False
    drop_modalities: tuple[str, ...] = ()
    fit: Callable[[nn.Module, TensorDictBase, int], None] | None = None
    return_conditioned: bool = True
    relabel: bool = True
    top_segments: float | None = None

    @property
    def learned(self) -> bool:
        return self.build is not None

    def modalities(self, modalities: Sequence[str]) -> list[str]:
        """The modalities it reads of ``modalities``."""
        return [m for m in modalities if m not in self.drop_modalities]

    def frame(self, frame: str) -> str:
        """The frame it reads when trained with ``frame``: ``"skill"`` needs the skill of every
        step, so a method not conditioned on skills reads the hole's frame at every step (the
        frame of every skill but the pick)."""
        if check_frame(frame) == "skill" and not self.skill_conditioned:
            return "hole"
        return frame

    @property
    def policy_kwargs(self) -> dict:
        """Its :class:`~torchrl_test.modules.HierarchicalPolicy` arguments."""
        return dict(skill_source="stm" if self.skill_transitions else "chain", condition_on_skill=self.skill_conditioned,
                    hold_return=not self.return_conditioned)


def _test_builder(stm: bool) -> Builder:
    def build(example, model, context_length, seed, loss):
        kwargs = dict(model)
        distribution = kwargs.pop("distribution", "normal")
        net = TESTModel.from_example(example, context_length=context_length, seed=seed, **kwargs)
        objective = TESTLoss(net.make_actor(distribution, ensemble=True), stm_coef=1.0 if stm else 0.0, **loss)
        return net, net.make_actor(distribution), objective

    return build


def _bc_builder(network: type, beta: bool) -> Builder:
    def build(example, model, context_length, seed, loss):
        net = network.from_example(example, seed=seed, **model)
        actor = net.make_actor()
        return net, actor, BCLoss(actor, beta=float(loss.get("beta", 0.0)) if beta else 0.0)

    return build


def _fit_abstraction(net: GSAPolicyNet, steps: TensorDictBase, seed: int) -> None:
    net.fit_abstraction(steps, seed=seed)


METHODS: dict[str, MethodSpec] = {spec.name: spec for spec in (
    MethodSpec("bc_gsa", "BC+GSA", _bc_builder(GSAPolicyNet, beta=True), fit=_fit_abstraction,
               return_conditioned=False, relabel=False),
    # LSTM+GMM keeps its mixture's plain likelihood (no beta-NLL weight).
    MethodSpec("lstm_gmm", "LSTM+GMM", _bc_builder(LSTMGMMNet, beta=False), return_conditioned=False, relabel=False),
    MethodSpec("filtered_bc", "Filtered BC (top 10%)", _test_builder(stm=True), skill_transitions=True,
               skill_conditioned=True, return_conditioned=False, relabel=False, top_segments=0.1),
    MethodSpec("test_wo_stm", "TEST w/o STM", _test_builder(stm=False)),
    MethodSpec("test_wo_tepo", "TEST w/o TEPO", _test_builder(stm=True), skill_transitions=True,
               skill_conditioned=True, drop_modalities=("tactile",)),
    MethodSpec("test_wo_relabel", "TEST w/o relabeling", _test_builder(stm=True), skill_transitions=True,
               skill_conditioned=True, relabel=False),
    MethodSpec("test", "TEST (Ours)", _test_builder(stm=True), skill_transitions=True, skill_conditioned=True),
    MethodSpec("heuristic", "Heuristic Policy"),
)}
LEARNED_METHODS = tuple(name for name, spec in METHODS.items() if spec.learned)


def get_method(method: str | MethodSpec) -> MethodSpec:
    """The spec of ``method`` (a name of :data:`METHODS` or a spec), else a ``ValueError`` listing them."""
    if isinstance(method, MethodSpec):
        return method
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known methods: {list(METHODS)}")
    return METHODS[method]
