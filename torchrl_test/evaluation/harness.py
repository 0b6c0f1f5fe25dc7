"""Evaluation runs: fixed, seeded initial-state lists so every method meets the same episodes.

Examples:
    >>> from torchrl_test.data.heuristics import HeuristicPolicy
    >>> states = initial_state_list("square_table", 2, seed=0)
    >>> states == initial_state_list("square_table", 2, seed=0)
    True
    >>> eps = evaluate_policy(HeuristicPolicy("square_table"), "square_table", states[:1], progress=False)
    >>> sorted(eps[0])[:4], eps[0]["episode"]
    (['episode', 'episode_steps', 'held_steps', 'return'], 0)
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import NestedKey
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, RenameTransform, RewardSum, Transform
from torchrl.envs.utils import step_mdp

from torchrl_test.data.dataset import resolve_furniture
from torchrl_test.data.heuristics import HeuristicPolicy
from torchrl_test.envs import FurnitureEnv
from torchrl_test.envs import task as task_module
from torchrl_test.envs.furniture import FurnitureSpec
from torchrl_test.evaluation.metrics import episode_metrics, tracked_tip_error
from torchrl_test.skills import Skill

__all__ = ["RAW_OBSERVATION_KEY", "TABLE_FURNITURE", "check_furniture", "episode_cap", "evaluate_policy",
           "evaluate_skill", "furniture_name", "import_furniture_modules", "initial_state_list", "make_eval_env",
           "rollout_evaluator"]

#: The pieces the paper's tables report (their columns): the training data's, in distribution,
#: and the zero-shot one. Any registered piece can be evaluated; these are the tables' defaults.
TABLE_FURNITURE = ("square_table", "stool")
#: Where an env with a policy's transforms keeps the cell's own observations.
RAW_OBSERVATION_KEY = "raw_observation"


def check_furniture(furniture: str | FurnitureSpec) -> str | FurnitureSpec:
    """``furniture`` (a name or a :class:`~torchrl_test.envs.furniture.FurnitureSpec`) as given if
    the registry knows it, else a ``ValueError`` listing the registered pieces and how to register
    one (:func:`~torchrl_test.data.dataset.resolve_furniture`).

    Examples:
        >>> check_furniture("stool")
        'stool'
    """
    resolve_furniture(furniture)
    return furniture


def furniture_name(furniture: str | FurnitureSpec) -> str:
    """The name of a piece given by name or by spec (what files and labels call it).

    Examples:
        >>> from torchrl_test.envs.furniture import get_furniture
        >>> furniture_name(get_furniture("stool")), furniture_name("square_table")
        ('stool', 'square_table')
    """
    return furniture.name if isinstance(furniture, FurnitureSpec) else furniture


def import_furniture_modules(modules: str | Sequence[str] | None, *, field: str = "furniture_module") -> list:
    """Import each of ``modules`` (importable names; ``None`` or empty: none) so the pieces they
    register (:func:`~torchrl_test.envs.furniture.register_furniture`) become nameable; returns
    the modules. A module that cannot be found raises a ``ValueError`` naming ``field`` and the
    module; one that fails while importing, an ``ImportError`` that says so.

    Examples:
        >>> import_furniture_modules(None)
        []
        >>> try:
        ...     import_furniture_modules("no_such_pieces")
        ... except ValueError as e:
        ...     print(str(e).split(":")[0])
        furniture_module='no_such_pieces'
    """
    if modules is None or modules == "":
        return []
    names = [modules] if isinstance(modules, str) else list(modules)
    imported = []
    for name in names:
        if not isinstance(name, str) or not name:
            raise TypeError(f"{field} must name importable modules, got {name!r} ({type(name).__name__})")
        try:
            imported.append(importlib.import_module(name))
        except ModuleNotFoundError as err:
            if err.name is not None and (name == err.name or name.startswith(err.name + ".")):
                raise ValueError(f"{field}={name!r}: no module {err.name!r} can be imported (it must lie on the "
                                 "Python path: the working directory or PYTHONPATH); name a module that registers "
                                 "its pieces with torchrl_test.envs.register_furniture") from None
            raise ImportError(f"{field}={name!r}: importing it failed: {err}") from err
        except Exception as err:
            raise ImportError(f"{field}={name!r}: importing it failed: {type(err).__name__}: {err}") from err
    return imported


def episode_cap(env) -> int:
    """The episode cap (policy steps) of a :class:`~torchrl_test.envs.FurnitureEnv`, transformed or
    not: its task config's ``max_steps``, or the piece's own cap when that is ``None``.

    Examples:
        >>> episode_cap(make_eval_env("square_table", max_steps=7))
        7
    """
    base = getattr(env, "base_env", env)
    task = base.task
    cap = task.config.max_steps
    if cap is None:
        cap = task_module.step_cap(task.spec)
    return int(cap)


def make_eval_env(furniture: str | FurnitureSpec = "square_table", *, transform: Transform | None = None,
                  reward_sum_key: NestedKey = "episode_reward", **kwargs) -> TransformedEnv:
    """A :class:`~torchrl_test.envs.FurnitureEnv` with a :class:`~torchrl.envs.transforms.RewardSum`
    and, when given, a policy's ``transform`` (a copy: its ``env_transform``); ``furniture`` is a
    registered name or a spec.

    The running episode reward lets a policy read ``r_i`` without the privileged state. With a
    ``transform``, the cell's own observations are kept under :data:`RAW_OBSERVATION_KEY` for
    the metrics and for controllers that read them (the heuristic). Keyword arguments go to
    :class:`~torchrl_test.envs.FurnitureEnv` (``initial_states``, ``vision_noise``, ``seed``, ...).
    """
    check_furniture(furniture)
    base = FurnitureEnv(furniture, **kwargs)
    parts: list[Transform] = [RewardSum(in_keys=["reward"], out_keys=[reward_sum_key])]
    if transform is not None:
        modalities = list(base.observation_spec["observation"].keys())
        parts.append(RenameTransform([("observation", m) for m in modalities],
                                     [(RAW_OBSERVATION_KEY, m) for m in modalities], create_copy=True))
        parts.extend(t.clone() for t in (transform if isinstance(transform, Compose) else [transform]))
    return TransformedEnv(base, Compose(*parts))


def initial_state_list(furniture: str | FurnitureSpec, num_episodes: int, seed: int = 0) -> list[dict]:
    """``num_episodes`` initial states of ``furniture`` drawn from ``numpy.random.default_rng(seed)``."""
    check_furniture(furniture)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    env = FurnitureEnv(furniture)
    rng = np.random.default_rng(seed)
    states = [env.task.sample_initial_state(rng) for _ in range(num_episodes)]
    env.close()
    return states


def evaluate_policy(policy: TensorDictModuleBase, furniture: str | FurnitureSpec, initial_states: Sequence[dict], *,
                    seed: int = 0, vision_noise: float | None = None, max_steps: int | None = None,
                    progress: bool | str = True, on_episode: Callable[[int, object], None] | None = None,
                    keep_keys: Sequence = ()) -> list[dict]:
    """Roll ``policy`` out from each of ``initial_states`` and return per-episode metrics.

    ``furniture`` is a registered name or a spec. Each episode runs up to ``max_steps`` policy
    steps (``None``: the env's own cap, :func:`episode_cap`), the number a failure's ``steps``
    counts. The env (sensor noise seeded ``seed``) replays the states in order; a policy with ``reseed``
    (the heuristic) is reseeded ``seed + episode`` before each episode. ``on_episode(i, rollout)``
    sees every rollout; ``keep_keys`` entries of each rollout are stored under ``"rollout"``. The
    env applies the policy's ``env_transform`` when it has one (the cell's own observations are
    then under :data:`RAW_OBSERVATION_KEY`).
    Besides :func:`~torchrl_test.evaluation.episode_metrics` and ``safety_events``, each record
    holds the privileged diagnosis :func:`~torchrl_test.evaluation.tracked_tip_error`.
    """
    check_furniture(furniture)
    transform = getattr(policy, "env_transform", None)
    env = make_eval_env(furniture, transform=transform, initial_states=list(initial_states),
                        vision_noise=vision_noise, seed=seed, max_steps=max_steps)
    max_steps = episode_cap(env)
    episodes = []
    iterator = range(len(initial_states))
    if progress:
        from tqdm.auto import tqdm

        desc = progress if isinstance(progress, str) else f"eval {furniture_name(furniture)}"
        iterator = tqdm(iterator, desc=desc, leave=False, mininterval=2.0)
    success = 0
    for i in iterator:
        if hasattr(policy, "reseed"):
            policy.reseed(seed + i)
        if hasattr(policy, "reset"):
            policy.reset()
        with torch.no_grad():
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
        record = {"episode": i, **episode_metrics(rollout, max_steps=max_steps)}
        record["safety_events"] = float((rollout.get(("next", "safety")) > 0).sum())
        # the cell's own observation each step led to, beside the true tip of the same ("next") state
        observed = ("next", RAW_OBSERVATION_KEY if transform else "observation")
        record.update(tracked_tip_error(rollout, observation_key=observed))
        if keep_keys:
            record["rollout"] = rollout.select(*keep_keys).clone()
        if on_episode is not None:
            on_episode(i, rollout)
        episodes.append(record)
        success += record["success"]
        if progress:
            iterator.set_postfix(success=f"{success / (i + 1):.2f}")
    env.close()
    return episodes


def evaluate_skill(policy: TensorDictModuleBase, skill: int, furniture: str | FurnitureSpec,
                   initial_states: Sequence[dict], *,
                   expert: TensorDictModuleBase | None = None, budget: int = 100, seed: int = 0,
                   vision_noise: float | None = None) -> list[dict]:
    """One skill in isolation: ``expert`` drives each episode to the start of ``skill``, then ``policy``.

    The expert (default: the heuristic, with privileged state) acts until it announces ``skill``;
    from that step ``policy`` acts, announcing ``skill``, until the env reports the skill's
    termination ``beta_z`` (``skill_done``), ``budget`` policy steps (default 100: a skill segment of
    the demonstrator at half its nominal pace), or the episode's end (the env's cap,
    :func:`episode_cap`). The
    policy is called on every step, so a context-window policy has the expert's observations in
    its window; a :class:`~torchrl_test.modules.HierarchicalPolicy` also gets the expert's
    executed actions and skills (``record_executed``) and is set to ``skill`` at the handoff.
    Where a chain of learned skills fails, this tells which link breaks, from the states the
    expert reaches.

    Returns, per episode: ``handed_over`` (the expert reached ``skill``), ``completed``,
    ``steps`` (policy steps) and ``safety_events``.

    Examples:
        >>> from torchrl_test.skills import Skill
        >>> states = initial_state_list("square_table", 1, seed=0)
        >>> evaluate_skill(HeuristicPolicy("square_table"), Skill.REACH, "square_table", states)[0]["completed"]
        True
    """
    check_furniture(furniture)
    skill = int(Skill.from_index(skill))
    if budget < 1:
        raise ValueError(f"budget must be >= 1 policy step, got {budget}")
    transform = getattr(policy, "env_transform", None)
    raw = RAW_OBSERVATION_KEY if transform is not None else "observation"
    expert = expert if expert is not None else HeuristicPolicy(furniture, observation_key=raw)
    env = make_eval_env(furniture, transform=transform, initial_states=list(initial_states),
                        vision_noise=vision_noise, seed=seed)
    cap = episode_cap(env)
    into_policy_space = [t for t in env.transform if hasattr(t, "action_from_env")]
    results = []
    for i in range(len(initial_states)):
        for module, s in ((expert, seed + i), (policy, seed + i)):
            if hasattr(module, "reseed"):
                module.reseed(s)
        if hasattr(policy, "reset"):
            policy.reset()
        td = env.reset()
        handed, completed, steps, safety = False, False, 0, 0
        with torch.no_grad():
            for _ in range(cap):
                theirs = None if handed else expert(td.clone())
                if not handed and int(theirs.get("skill")) == skill:
                    handed = True
                    # The handoff is imposed, not a skill_done (at the first step a fresh policy
                    # starts in its initial skill, the chain's first).
                    if hasattr(policy, "set_skill") and getattr(policy, "current_skill", None) is not None:
                        policy.set_skill(skill)
                        td.set("skill_done", torch.zeros_like(td.get("skill_done")))
                mine = policy(td.clone())
                if handed:
                    td.set("action", mine.get("action"))
                    td.set("skill", torch.tensor(skill))
                    steps += 1
                else:
                    td.set("action", theirs.get("action"))
                    td.set("skill", theirs.get("skill"))
                    for t in into_policy_space:  # the env's inverse transforms map it back onto the expert's
                        td = t.action_from_env(td)
                    if hasattr(policy, "record_executed"):
                        policy.record_executed(td.get("action"), theirs.get("skill"))
                td = env.step(td)
                nxt = td.get("next")
                if handed:
                    safety += int(nxt.get("safety").item() > 0)
                    completed = bool(nxt.get("skill_done").item())
                if completed or steps >= budget or bool(nxt.get("done").item()):
                    break
                td = step_mdp(td)
        results.append({"episode": i, "handed_over": handed, "completed": completed, "steps": steps,
                        "safety_events": safety})
    env.close()
    return results


def rollout_evaluator(policy: TensorDictModuleBase, furniture: str | FurnitureSpec = "square_table", *,
                      num_episodes: int = 5, state_seed: int = 1234, seed: int = 0,
                      prefix: str = "") -> Callable[[], dict]:
    """A zero-argument callable for :class:`~torchrl_test.trainers.EvaluationHook`: rollout metrics.

    Each call rolls ``policy`` (e.g. a :class:`~torchrl_test.modules.HierarchicalPolicy` over the
    model being trained) out from the same ``num_episodes`` seeded initial states and returns the
    mean success, steps (failures at the cap) and return, keyed ``<prefix>success`` etc. (the hook
    logs them under ``eval/``).

    Examples:
        >>> from torchrl_test.data.heuristics import HeuristicPolicy
        >>> evaluate = rollout_evaluator(HeuristicPolicy("square_table"), num_episodes=1)
        >>> sorted(evaluate())
        ['return', 'steps', 'success']
    """
    states = initial_state_list(furniture, num_episodes, state_seed)

    def evaluate() -> dict:
        episodes = evaluate_policy(policy, furniture, states, seed=seed, progress=False)
        return {f"{prefix}{name}": sum(e[name] for e in episodes) / len(episodes)
                for name in ("success", "steps", "return")}

    return evaluate
