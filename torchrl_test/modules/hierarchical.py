"""TEST's hierarchical inference (Algorithm 1, second half) as a TorchRL policy.

:class:`HierarchicalPolicy` keeps, for every env of a batch, the context window
``c_i = {R, o, z, a}`` of the last ``H`` steps, updates the reward-to-go as
``R_i = max(R_{i-1} - r_i, 0)`` from a target return, acts with the mode of the wrapped actor
(the TEPO ensemble's Gaussian for TEST), and when the env reports ``skill_done`` switches skill
to the argmax of the STM logits ``p(z' | z, c_i)`` over the other skills. It reads only the
observation modalities, ``skill_done``, the timestep and the running episode reward
(``"episode_reward"``, written by :class:`torchrl.envs.transforms.RewardSum`); never the
privileged ``("state", ...)`` entries, nor any dataset skill label. It plays the role of
TorchRL's ``DecisionTransformerInferenceWrapper`` for a skill-conditioned model.

The same class drives the baselines: ``skill_source="chain"`` advances the announced skill along
the canonical chain at each ``skill_done`` (policies without a skill model: the announced skill
only tells the cell which goal it scores, it never reaches their network), and
``condition_on_skill=False`` feeds the network a constant skill token (TEST w/o STM).

A policy trained on transformed data (its frame and standardization) acts on an env with the
same transforms: ``env_transform`` holds them, and
``TransformedEnv(env, policy.env_transform.clone())`` is the env it is deployed on (the
evaluation harness builds it so).

``policy.to(device)`` (e.g. ``"cuda"``) moves the actor and the context window: the env's entries
are read onto that device and the outputs are written back on the device of the input, so a CPU
env (the cell) steps a CUDA policy; the env's copy of ``env_transform`` follows the env's device.

Examples:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.envs.transforms import RewardSum
    >>> from torchrl_test.data.synthetic import synthetic_trajectories
    >>> from torchrl_test.envs import FurnitureEnv
    >>> from torchrl_test.modules import TESTModel
    >>> model = TESTModel.from_example(synthetic_trajectories(1, seed=0)[:4], embed_dim=16,
    ...                                num_layers=1, num_heads=2, context_length=4, seed=0)
    >>> policy = HierarchicalPolicy(model.make_actor(), context_length=4, target_return=10.0)
    >>> env = TransformedEnv(FurnitureEnv("square_table", seed=0),
    ...                      RewardSum(in_keys=["reward"], out_keys=["episode_reward"]))
    >>> td = env.rollout(3, policy)
    >>> td["action"].shape, td["skill"].dtype
    (torch.Size([3, 7]), torch.int64)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

from torchrl_test.modules.ensemble import ActorEnsemble
from torchrl_test.modules.skill_transformer import SkillTransformer, _mode_network
from torchrl_test.skills import NUM_SKILLS, Skill

__all__ = ["HierarchicalPolicy", "SKILL_CHAIN", "SKILL_SOURCES", "TESTInferenceWrapper", "target_returns"]

#: The canonical skill order of the one-leg assembly (screw and adjust alternate until threaded).
SKILL_CHAIN = {Skill.PICK: Skill.REACH, Skill.REACH: Skill.INSERT, Skill.INSERT: Skill.SCREW,
               Skill.SCREW: Skill.ADJUST, Skill.ADJUST: Skill.SCREW}
SKILL_SOURCES = ("stm", "chain")


def target_returns(target_return: float | Sequence[float] | torch.Tensor) -> torch.Tensor:
    """``R_0`` of each skill (``[NUM_SKILLS]``, float32) from one number or one per skill; a
    ``ValueError`` for another count or a value that is not finite.

    Examples:
        >>> target_returns(2.0).tolist()
        [2.0, 2.0, 2.0, 2.0, 2.0]
    """
    values = torch.as_tensor(target_return, dtype=torch.float32).reshape(-1)
    if values.numel() == 1:
        values = values.expand(NUM_SKILLS)
    if values.numel() != NUM_SKILLS:
        raise ValueError(f"target_return: one number or {NUM_SKILLS} (one per skill), got {values.numel()}")
    if not torch.isfinite(values).all():
        raise ValueError(f"target_return must be finite, got {values.tolist()}")
    return values.clone()


class HierarchicalPolicy(TensorDictModuleBase):
    """Hierarchical inference over a context-window actor, batched over parallel envs.

    Args:
        actor: a module reading a ``[B, H]`` window in the dataset schema and writing
            ``action_key`` (its deterministic action: TorchRL's default interaction of
            :meth:`TESTModel.make_actor <torchrl_test.modules.TESTModel.make_actor>` is the
            mode) and, for ``skill_source="stm"``, ``skill_logits_key``.

    Keyword Args:
        context_length: ``H``.
        target_return: ``R_0``, the reward-to-go a segment starts from: one number, or one per
            skill (:data:`~torchrl_test.skills.NUM_SKILLS` numbers, indexed by skill). At every
            skill switch the reward-to-go restarts at the new skill's ``R_0`` (the data's
            reward-to-go sums a segment's rewards); within a segment ``R_i = R_{i-1} - r_i``.
        hold_return: condition every step on its skill's ``R_0``, never on ``R_{i-1} - r_i`` (the
            control of a return-conditioned policy whose return input carries no feedback).
        observation_keys: the observation entries copied into the window (default: the actor's
            modality keys if it wraps a TEST model, else proprio, vision and tactile).
        skill_source: ``"stm"`` (argmax of the STM logits over the skills other than the one
            that terminated, at ``skill_done``) or ``"chain"``
            (:data:`SKILL_CHAIN`).
        condition_on_skill: write the current skill into the window's skill token; False writes
            ``initial_skill`` at every step (a policy trained without skills).
        initial_skill: ``z_0``.
        action_key, skill_key, skill_logits_key, return_to_go_key, timestep_key, mask_key: keys
            of the window and of the env (``skill_key`` is written to the env).
        skill_done_key: the env's skill-termination flag (``beta_z``). Optional: ``None`` (or an
            input without the entry) means no env-signalled switching.
        stm_switching: also switch, without any env signal, whenever the STM's most likely skill
            differs from the current one (``skill_source="stm"`` only; off for the cell, whose
            skills end at ``skill_done``).
        reward_sum_key: the running episode reward (a :class:`~torchrl.envs.transforms.RewardSum`).
        step_count_key: the env entry holding the step index (default ``timestep_key``; TorchRL's
            :class:`~torchrl.envs.transforms.StepCounter` writes ``"step_count"``), written to
            the window's ``timestep_key``.
        action_spec: the env's action spec (or ``spec``, as TorchRL's actors name it), giving
            the window's action size; ``action_dim``: the size itself. Neither given: the actor's
            own ``spec``, else an ``action_dim`` attribute of the network it wraps (the TEST model,
            the baselines), else the input's ``action_key`` entry; none of these is refused.
        record_keys: actor outputs whose last window position is copied to the output at each
            step (e.g. ``"hidden"``, the embedding of the current skill token, for the t-SNE).
        env_transform: the transforms of the env this policy acts on (the frame and the
            standardization its actor was trained with), or None: the env as it is. Its output
            keys that the policy needs (a :class:`~torchrl_test.transforms.HoleFrame`'s
            ``frame_key``) are among :attr:`in_keys`, so an env without them is refused.

    The window holds the actions as the actor emitted them, in the actor's space (with an
    ``env_transform``: the hole's frame, standardized); the env clips what it executes to its
    bounds, the window keeps the unclipped action, as the training data hold the demonstrator's
    planned ones.

    Reset: a row whose ``timestep`` is 0 starts a new episode (its window is cleared). The
    policy keeps one window per row; a batch of another size restarts every row.
    """

    def __init__(self, actor: TensorDictModuleBase, *, context_length: int, target_return: float | Sequence[float],
                 observation_keys: Sequence[NestedKey] | None = None, skill_source: str = "stm",
                 condition_on_skill: bool = True, initial_skill: int = int(Skill.PICK),
                 action_key: NestedKey = "action", skill_key: NestedKey = "skill",
                 skill_logits_key: NestedKey = "skill_logits", return_to_go_key: NestedKey = "return_to_go",
                 timestep_key: NestedKey = "timestep", mask_key: NestedKey = "mask",
                 skill_done_key: NestedKey | None = "skill_done", reward_sum_key: NestedKey = "episode_reward",
                 record_keys: Sequence[NestedKey] = (), env_transform: Transform | None = None,
                 action_spec=None, spec=None, action_dim: int | None = None, stm_switching: bool = False,
                 step_count_key: NestedKey | None = None, hold_return: bool = False) -> None:
        super().__init__()
        if skill_source not in SKILL_SOURCES:
            raise ValueError(f"skill_source must be one of {SKILL_SOURCES}, got {skill_source!r}")
        if context_length < 1:
            raise ValueError(f"context_length must be >= 1, got {context_length}")
        if not 0 <= int(initial_skill) < NUM_SKILLS:
            raise ValueError(f"initial_skill must lie in [0, {NUM_SKILLS}), got {initial_skill}")
        if action_spec is not None and spec is not None:
            raise ValueError("pass action_spec or spec, not both")
        if stm_switching and skill_source != "stm":
            raise ValueError("stm_switching needs skill_source='stm'")
        self.actor = actor
        if observation_keys is None:
            encoder = _encoder_of(actor)
            if encoder is not None:
                observation_keys = list(encoder.modality_keys.values())
            else:
                observation_keys = [k for k in actor.in_keys if isinstance(k, tuple) and k[0] == "observation"]
            if not observation_keys:
                raise ValueError("pass observation_keys: the actor reads no ('observation', ...) entry")
        self.observation_keys = [k if isinstance(k, tuple) else (k,) for k in observation_keys]
        self.context_length = int(context_length)
        self.register_buffer("_targets", target_returns(target_return), persistent=False)
        self.hold_return = bool(hold_return)
        self.skill_source = skill_source
        self.condition_on_skill = bool(condition_on_skill)
        self.initial_skill = int(initial_skill)
        self.action_key, self.skill_key, self.skill_logits_key = action_key, skill_key, skill_logits_key
        self.return_to_go_key, self.timestep_key, self.mask_key = return_to_go_key, timestep_key, mask_key
        self.skill_done_key, self.reward_sum_key = skill_done_key, reward_sum_key
        self.stm_switching = bool(stm_switching)
        self.action_spec = action_spec if action_spec is not None else spec
        self.action_dim = _action_dim_of(self.action_spec, action_dim, actor, action_key)
        self.env_transform = env_transform
        self.frame_keys = [t.frame_key for t in _transforms(env_transform) if hasattr(t, "frame_key")]
        # skill_done is optional (an input without it: no env-signalled switching): not an in_key
        self.step_count_key = timestep_key if step_count_key is None else step_count_key
        self.in_keys = [*self.observation_keys, self.step_count_key, reward_sum_key, *self.frame_keys]
        self.record_keys = list(record_keys)
        self.out_keys = [action_key, skill_key, return_to_go_key, *self.record_keys]
        chain = torch.arange(NUM_SKILLS)
        for z, nxt in SKILL_CHAIN.items():
            chain[int(z)] = int(nxt)
        self.register_buffer("_chain", chain, persistent=False)
        self._mode_network = _mode_network(actor)
        self.reset()

    # -- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every window (the next call starts fresh episodes)."""
        self._window: TensorDictBase | None = None
        self._skill: torch.Tensor | None = None
        self._rtg: torch.Tensor | None = None
        self._reward_sum: torch.Tensor | None = None

    @property
    def target_return(self) -> torch.Tensor:
        """``R_0`` of each skill (``[NUM_SKILLS]``)."""
        return self._targets

    @property
    def current_skill(self) -> torch.Tensor | None:
        """The skill each row executes now (``[B]``), None before the first call."""
        return self._skill

    def set_skill(self, skill: int) -> None:
        """Make every row execute ``skill`` from the next call on (a skill imposed from outside)."""
        if self._skill is None:
            raise RuntimeError("set_skill: call the policy on a step first")
        self._skill = torch.full_like(self._skill, int(Skill.from_index(skill)))

    def record_executed(self, action: torch.Tensor, skill: torch.Tensor) -> None:
        """Overwrite the last step's action and the current skill with what another controller did.

        For a handoff (:func:`~torchrl_test.evaluation.evaluate_skill`): call the policy on every
        step so its window sees every observation, let another controller act, and record that
        controller's action and skill here, so the window holds the executed history. Batched
        like the last call (``[B, A]`` and ``[B]``, or unbatched).
        """
        if self._window is None:
            raise RuntimeError("record_executed: call the policy on the step first")
        batch = self._window.shape[0]
        self._window.get(self.action_key)[:, -1] = action.reshape(batch, -1).to(self._window.get(self.action_key))
        self._skill = skill.reshape(batch).long().to(self._device, copy=True)
        if self.condition_on_skill:
            self._window.get(self.skill_key)[:, -1] = self._skill

    @property
    def return_to_go(self) -> torch.Tensor | None:
        """The current reward-to-go ``R_i`` of each row (``[B]``)."""
        return self._rtg

    def _read(self, td: TensorDictBase, key: NestedKey, default=None) -> torch.Tensor:
        value = td.get(key, default)
        if value is None:
            hint = " (wrap the env with a RewardSum)" if key == self.reward_sum_key else ""
            if key in self.frame_keys:
                hint = " (act on TransformedEnv(env, policy.env_transform.clone()))"
            raise KeyError(f"HierarchicalPolicy: the input has no entry {key!r}{hint}")
        return value

    @property
    def _device(self) -> torch.device:
        """Where the window lives: the device the policy was moved to (that of its buffers)."""
        return self._targets.device

    def _init_window(self, td: TensorDictBase, batch: int) -> None:
        h, device = self.context_length, self._device
        fields = {key: torch.zeros(batch, h, *self._read(td, key).shape[1:], dtype=self._read(td, key).dtype,
                                   device=device) for key in self.observation_keys}
        window = TensorDict(fields, batch_size=[batch, h])
        window.set(self.return_to_go_key, torch.zeros(batch, h, 1, device=device))
        window.set(self.skill_key, torch.zeros(batch, h, dtype=torch.long, device=device))
        window.set(self.timestep_key, torch.zeros(batch, h, dtype=torch.long, device=device))
        window.set(self.mask_key, torch.zeros(batch, h, dtype=torch.bool, device=device))
        window.set(self.action_key, torch.zeros(batch, h, self._action_dim(td, window), device=device))
        self._window = window
        # the window's tensors by role (observations by key), rolled and written in place
        self._leaves = {key: window.get(key) for key in self.observation_keys}
        self._leaves.update({role: window.get(key) for role, key in (
            ("return_to_go", self.return_to_go_key), ("skill", self.skill_key), ("timestep", self.timestep_key),
            ("mask", self.mask_key), ("action", self.action_key))})
        self._skill = torch.full((batch,), self.initial_skill, dtype=torch.long, device=device)
        self._rtg = self._targets[self._skill].clone()
        self._reward_sum = torch.zeros(batch, device=device)

    def _action_dim(self, td: TensorDictBase, window: TensorDictBase) -> int:
        if self.action_dim is not None:
            return self.action_dim
        action = td.get(self.action_key, None)
        if action is not None:
            return action.shape[-1]
        # Last resort: an actor that does not read the action token says its size by acting once.
        error = None
        try:
            action = self._act(window).get(self.action_key, None)
        except (KeyError, RuntimeError, ValueError) as err:
            error = err
        if action is None:
            raise ValueError(
                "HierarchicalPolicy: the action size is unknown: pass action_spec=env.action_spec (or "
                "action_dim=...), or give the actor a spec (TESTModel.make_actor(spec=...))"
            ) from error
        return action.shape[-1]

    # -- acting --------------------------------------------------------------------------
    def _act(self, window: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            if self._mode_network is not None:
                network, sample_key, loc_key, default = self._mode_network
                if (interaction_type() or default) is InteractionType.DETERMINISTIC:
                    # the Gaussian's deterministic sample is its loc: no distribution to build
                    out = network(window.copy())
                    return out.set(sample_key, out.get(loc_key))
            if isinstance(self.actor, ActorEnsemble):  # it reads out the window's last step alone
                return self.actor(window.copy(), last_step=True)
            return self.actor(window.copy())

    def _stm_logits(self, out: TensorDictBase) -> torch.Tensor:
        logits = out.get(self.skill_logits_key, None)
        if logits is None:
            raise KeyError(f"HierarchicalPolicy(skill_source='stm'): the actor wrote no {self.skill_logits_key!r}")
        return logits

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1:
            raise ValueError(f"HierarchicalPolicy expects an unbatched or [B] input, got {tuple(tensordict.batch_size)}")
        unbatched = tensordict.batch_dims == 0
        batch = 1 if unbatched else tensordict.batch_size[0]
        device = self._device
        timestep = self._read(tensordict, self.step_count_key)
        out_device = timestep.device  # the outputs go back where the env's entries are
        timestep = timestep.reshape(batch).long().to(device)
        skill_done = tensordict.get(self.skill_done_key, None) if self.skill_done_key is not None else None
        skill_done = None if skill_done is None else skill_done.reshape(batch).bool().to(device)
        reward_sum = self._read(tensordict, self.reward_sum_key).reshape(batch).float().to(device)
        for key in self.frame_keys:  # the env applies this policy's transforms
            self._read(tensordict, key)
        if self._window is None or self._window.shape[0] != batch:
            self._init_window(tensordict.unsqueeze(0) if unbatched else tensordict, batch)
        fresh = timestep == 0
        any_fresh = bool(fresh.any())
        # R_i = R_{i-1} - r_i, r_i the reward of the step that led here; R_0 of the skill at a start.
        reward = reward_sum - self._reward_sum
        skill = self._skill
        if any_fresh:
            skill = torch.where(fresh, torch.full_like(skill, self.initial_skill), skill)
        rtg = self._rtg - reward if not self.hold_return else self._targets[skill]
        if any_fresh:
            rtg = torch.where(fresh, self._targets[skill], rtg)
            self._reward_sum = torch.where(fresh, torch.zeros_like(reward_sum), reward_sum)
        else:
            self._reward_sum = reward_sum.clone()  # not a view of the env's entry
        # Slide the window by one step (fresh rows: cleared), write step i at the end.
        leaves = self._leaves
        for leaf in leaves.values():
            leaf.copy_(leaf.roll(-1, 1))
        if any_fresh:
            leaves["mask"] &= ~fresh[:, None]
        for key in self.observation_keys:
            leaves[key][:, -1] = self._read(tensordict, key).to(device)
        leaves["return_to_go"][:, -1, 0] = rtg
        leaves["action"][:, -1] = 0.0  # a_i is not known yet (the z_i token never sees it)
        leaves["timestep"][:, -1] = timestep
        leaves["mask"][:, -1] = True
        leaves["skill"][:, -1] = skill if self.condition_on_skill else self.initial_skill
        window = self._window
        out = self._act(window)
        switch = None
        if skill_done is not None:
            switch = skill_done & ~fresh if any_fresh else skill_done
        if self.stm_switching:  # the STM alone decides: its most likely skill, when another one
            predicted = self._stm_logits(out)[:, -1].argmax(-1)
            stm_switch = (predicted != skill) & ~fresh
            switch = stm_switch if switch is None else switch | stm_switch
        if switch is not None and bool(switch.any()):
            if self.skill_source == "stm":
                logits = self._stm_logits(out)
                # The skill that just terminated is not re-entered: its termination holds where it
                # stopped. The data's only self-"transitions" are the final segments' labels
                # (no next skill), which an STM reproduces near the end of the thread.
                proposed = logits[:, -1].scatter(-1, skill[:, None], float("-inf")).argmax(-1)
                if self.stm_switching:
                    proposed = torch.where(stm_switch, predicted, proposed)
            else:
                proposed = self._chain[skill]
            skill = torch.where(switch, proposed, skill)
            rtg = torch.where(switch, self._targets[skill], rtg)  # a new segment: its skill's R_0
            leaves["return_to_go"][:, -1, 0] = rtg
            if self.condition_on_skill:
                leaves["skill"][:, -1] = skill
            again = self._act(window)
            out = out.clone()
            out.get(self.action_key)[switch] = again.get(self.action_key)[switch]
        action = out.get(self.action_key)[:, -1].clone()
        leaves["action"][:, -1] = action
        self._skill, self._rtg = skill, rtg
        outputs = {self.action_key: action, self.skill_key: skill.clone(), self.return_to_go_key: rtg.unsqueeze(-1).clone()}
        for key in self.record_keys:
            outputs[key] = out.get(key)[:, -1].clone()
        for key, value in outputs.items():
            tensordict.set(key, (value.squeeze(0) if unbatched else value).to(out_device))
        return tensordict


class TESTInferenceWrapper(HierarchicalPolicy):
    """The context-keeping inference wrapper of a TEST actor on any TorchRL env.

    TorchRL's :class:`~torchrl.modules.DecisionTransformerInferenceWrapper` for the skill
    transformer: a plain actor from :meth:`TESTModel.make_actor
    <torchrl_test.modules.TESTModel.make_actor>` reads ``[B, H]`` windows, an env step is
    unbatched (or ``[B]``); this wrapper keeps each env's window of the last ``H`` steps
    (left-padded, masked), conditions it on the reward-to-go ``R_i = R_{i-1} - r_i`` and
    writes the last position's action, so ``env.rollout(n, wrapper)`` works on any env. It is
    :class:`HierarchicalPolicy` with defaults that need nothing of the furniture cell:

    - the observation entries are the model's ``modality_keys``;
    - the step counter is TorchRL's :class:`~torchrl.envs.transforms.StepCounter`
      (``"step_count"``), the running reward its :class:`~torchrl.envs.transforms.RewardSum`
      (``"episode_reward"``): wrap the env with both;
    - the action size comes from ``spec`` (``env.action_spec``) or the actor's spec;
    - no ``skill_done``: the skill stays ``initial_skill`` unless ``stm_switching=True`` lets
      the STM switch it.

    Args:
        actor: a window actor (``TESTModel.make_actor()``, or any module reading ``[B, H]``
            windows and writing ``action_key``).

    Keyword Args:
        target_return: ``R_0``.
        context_length: ``H`` (default: the wrapped model's ``context_length``).
        spec: the env's action spec (optional when the actor has one).
        initial_skill: the skill token the window carries (default 0).
        step_count_key: the env's step index (default ``"step_count"``, TorchRL's StepCounter).
        **kwargs: as :class:`HierarchicalPolicy` (``observation_keys``, ``reward_sum_key``,
            ``skill_done_key``, ``stm_switching``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_test.modules import TESTModel
        >>> example = TensorDict({"obs": torch.zeros(1, 4, 3), "action": torch.zeros(1, 4, 2),
        ...     "return_to_go": torch.zeros(1, 4, 1), "skill": torch.zeros(1, 4, dtype=torch.long),
        ...     "timestep": torch.zeros(1, 4, dtype=torch.long)}, batch_size=[1, 4])
        >>> model = TESTModel.from_example(example, observation_key="obs", embed_dim=16, num_layers=1,
        ...                                num_heads=2, context_length=4, seed=0)
        >>> policy = TESTInferenceWrapper(model.make_actor(), target_return=1.0)
        >>> step = TensorDict({"obs": torch.zeros(3), "step_count": torch.zeros(1, dtype=torch.long),
        ...                    "episode_reward": torch.zeros(1)}, batch_size=[])
        >>> policy(step)["action"].shape
        torch.Size([2])
    """

    def __init__(self, actor: TensorDictModuleBase, *, target_return: float, context_length: int | None = None,
                 spec=None, initial_skill: int = 0, step_count_key: NestedKey = "step_count",
                 skill_done_key: NestedKey | None = None, **kwargs) -> None:
        if context_length is None:
            encoder = _encoder_of(actor)
            if encoder is None:
                raise ValueError("pass context_length: the actor wraps no SkillTransformer")
            context_length = encoder.context_length
        super().__init__(actor, context_length=context_length, target_return=target_return, spec=spec,
                         initial_skill=initial_skill, step_count_key=step_count_key, skill_done_key=skill_done_key,
                         **kwargs)


def _encoder_of(actor: TensorDictModuleBase):
    """The :class:`~torchrl_test.modules.SkillTransformer` inside ``actor``, or None."""
    return next((m for m in actor.modules() if isinstance(m, SkillTransformer)), None)


def _action_dim_of(spec, action_dim: int | None, actor: TensorDictModuleBase, action_key: NestedKey) -> int | None:
    """The window's action size: ``action_dim``, else ``spec``'s, else the actor's spec, else an
    ``action_dim`` attribute of a module in the actor; None if none says."""
    if action_dim is not None:
        return int(action_dim)
    for candidate in (spec, getattr(actor, "spec", None)):
        if candidate is None:
            continue
        if isinstance(candidate, Composite):
            candidate = candidate.get(action_key, None) if action_key in candidate.keys(True, True) else None
        if candidate is not None and candidate.shape is not None and len(candidate.shape):
            return int(candidate.shape[-1])
    for module in actor.modules():
        value = getattr(module, "action_dim", None)
        if isinstance(value, int) and not isinstance(value, bool) and value > 0:
            return value
    return None


def _transforms(transform: Transform | None) -> list[Transform]:
    """The transforms of ``transform`` (a :class:`~torchrl.envs.transforms.Compose` or one), flat."""
    if transform is None:
        return []
    inner = getattr(transform, "transforms", None)
    return [t for part in inner for t in _transforms(part)] if inner is not None else [transform]
