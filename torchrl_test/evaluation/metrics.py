"""The paper's evaluation metrics, per episode and aggregated with 95% confidence intervals.

Per episode (:func:`episode_metrics`, from an ``env.rollout`` of one episode):

- ``success``: the leg is assembled at the last step (ASR is its mean);
- ``steps``: policy steps, a failed episode counted at the step cap (``max_steps``: the piece's
  :func:`~torchrl_test.envs.task.step_cap`, 300 for the built-in pieces; AS is its mean);
- ``return``: the sum of the cell's rewards;
- ``steps_<skill>``: policy steps announced with each skill.

A privileged diagnosis, never a score (:func:`tracked_tip_error`): how far the tracked leg tip
the policy was told about was from the true one while the pads held the leg.

Aggregated (:func:`aggregate`, :func:`aggregate_seeds`): each metric's mean with two 95%
intervals, one over the pooled episodes (:func:`mean_ci`; it ignores that the episodes of one
training seed share a policy) and one over the training seeds' means (:func:`seed_ci`; NaN for a
single seed). :func:`return_steps_correlation` tells how far the return ranks episodes as AS does.

AR normalizes returns by the heuristic's mean return ``R_h`` on the same initial states. The
cell's returns are often negative (time penalty and goal distances outweigh the arrival
bonuses), where the paper's ratio ``R / R_h`` would rank a worse method higher, so we use
``AR = 1 + (R - R_h) / |R_h|`` (:func:`normalized_return`): it equals ``R / R_h`` whenever
``R_h > 0``, is 1 for the heuristic, and higher is better for every sign.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> ep = TensorDict({"skill": torch.tensor([0, 0, 1]),
    ...                  ("next", "reward"): torch.tensor([[-1.0], [4.0], [-0.5]]),
    ...                  ("next", "success"): torch.tensor([[False], [False], [True]])}, batch_size=[3])
    >>> m = episode_metrics(ep)
    >>> m["success"], m["steps"], m["return"], m["steps_pick"], m["steps_reach"]
    (1.0, 3.0, 2.5, 2.0, 1.0)
    >>> normalized_return(2.5, reference=-5.0)
    2.5
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from statistics import NormalDist

import torch
from tensordict import NestedKey, TensorDictBase

from torchrl_test.envs.observations import PROPRIO, VISION
from torchrl_test.envs.task import step_cap
from torchrl_test.skills import SKILL_NAMES

__all__ = ["MAX_STEPS", "aggregate", "aggregate_seeds", "episode_metrics", "mean_ci", "normalized_return",
           "return_steps_correlation", "seed_ci", "t_quantile", "tracked_tip_error"]

#: The built-in pieces' step cap, 300 (:func:`~torchrl_test.envs.task.step_cap` of the square table and
#: of the stool alike): the default of :func:`episode_metrics`; a piece of a longer thread passes its own.
MAX_STEPS = step_cap("square_table")


def episode_metrics(rollout: TensorDictBase, *, max_steps: int = MAX_STEPS, skill_key: NestedKey = "skill",
                    reward_key: NestedKey = ("next", "reward"), success_key: NestedKey = ("next", "success")) -> dict:
    """Success, steps (failures at ``max_steps``), return and steps per skill of one ``[T]`` episode."""
    if rollout.batch_dims != 1 or rollout.shape[0] == 0:
        raise ValueError(f"episode_metrics expects one non-empty episode [T], got batch size {tuple(rollout.batch_size)}")
    for key in (skill_key, reward_key, success_key):
        if rollout.get(key, None) is None:
            raise KeyError(f"episode_metrics: the rollout has no entry {key!r}")
    success = bool(rollout.get(success_key).reshape(rollout.shape[0], -1)[-1].any())
    steps = rollout.shape[0]
    out = {
        "success": float(success),
        "steps": float(steps if success else max_steps),
        "episode_steps": float(steps),
        "return": float(rollout.get(reward_key).sum()),
    }
    skill = rollout.get(skill_key).reshape(-1).long()
    counts = torch.bincount(skill, minlength=len(SKILL_NAMES))
    for i, name in enumerate(SKILL_NAMES):
        out[f"steps_{name}"] = float(counts[i])
    return out


def tracked_tip_error(rollout: TensorDictBase, *, hold_force: float = 1.0,
                      observation_key: NestedKey = ("next", "observation"),
                      state_key: NestedKey = ("next", "state")) -> dict:
    """Median and largest distance (m) of the tracked leg tip from the true one over the held steps.

    The tracked tip is what the policy read: the hole's estimated position less the tip's offset
    to it (``vision``); the true tip is the privileged ``leg_pose``. A step counts as held when
    both pads press harder than ``hold_force`` (N, ``proprio``'s pad forces), as the cell's
    :class:`~torchrl_test.envs.sensors.HeldPartTracker` judges. Errors are ``None`` when the leg
    was never held.
    """
    obs, state = rollout.get(observation_key), rollout.get(state_key)
    n = rollout.numel()
    vision, proprio = obs.get("vision").reshape(n, -1), obs.get("proprio").reshape(n, -1)
    tracked = VISION.get(vision, "hole_pos") - VISION.get(vision, "tip_offset")
    true = state.get("leg_pose").reshape(n, -1)[:, :3]
    held = (PROPRIO.get(proprio, "pad_force") > hold_force).all(-1)
    error = (tracked - true)[held].norm(dim=-1)
    if error.numel() == 0:
        return {"tracked_tip_error": None, "tracked_tip_error_max": None, "held_steps": 0}
    return {"tracked_tip_error": float(error.median()), "tracked_tip_error_max": float(error.max()),
            "held_steps": int(error.numel())}


def normalized_return(value, reference: float):
    """``1 + (value - reference) / |reference|`` (``value / reference`` when ``reference > 0``)."""
    if reference == 0 or not math.isfinite(reference):
        raise ValueError(f"cannot normalize by a reference return of {reference}")
    return 1.0 + (value - reference) / abs(reference)


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of its Student-t confidence interval (0 for fewer than 2 values).

    Examples:
        >>> m, h = mean_ci([1.0, 2.0, 3.0])
        >>> m, round(h, 3)
        (2.0, 2.484)
    """
    values = [float(v) for v in values]
    if not values:
        raise ValueError("mean_ci of no values")
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, t_quantile(0.5 + confidence / 2, n - 1) * math.sqrt(var / n)


def aggregate(episodes: Iterable[Mapping[str, float]], *, reference_return: float | None = None) -> dict:
    """Mean and 95% CI of every metric over ``episodes`` (pooled over training seeds), each over
    the episodes that define it (a ``None`` is left out).

    Adds ``AR`` (per-episode :func:`normalized_return` against ``reference_return``), ``ASR`` and
    ``AS`` as aliases of ``success`` and ``steps``. Returns ``{name: (mean, half_width)}`` and
    ``"episodes"``.

    Examples:
        >>> eps = [{"success": 1.0, "steps": 20.0, "return": -4.0}, {"success": 0.0, "steps": 80.0, "return": -12.0}]
        >>> agg = aggregate(eps, reference_return=-8.0)
        >>> agg["ASR"][0], agg["AS"][0], agg["AR"][0], agg["episodes"]
        (0.5, 50.0, 1.0, 2)
    """
    episodes = list(episodes)
    if not episodes:
        raise ValueError("aggregate of no episodes")
    names = sorted({k for e in episodes for k, v in e.items() if isinstance(v, (int, float)) and not isinstance(v, bool)})
    out: dict = {"episodes": len(episodes)}
    for name in names:
        out[name] = mean_ci([e[name] for e in episodes if e.get(name) is not None])
    out["ASR"], out["AS"] = out["success"], out["steps"]
    if reference_return is not None:
        out["AR"] = mean_ci([normalized_return(e["return"], reference_return) for e in episodes])
    return out


def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom.

    SciPy's when installed; otherwise exact for ``df <= 2`` and the Cornish-Fisher expansion
    about the normal quantile beyond (within 0.2% of the exact value at ``p = 0.975`` for
    ``df >= 3``, within 1e-6 for ``df >= 15``).

    Examples:
        >>> round(t_quantile(0.975, 2), 4), round(t_quantile(0.975, 1), 3)
        (4.3027, 12.706)
    """
    if not 0.0 < p < 1.0 or df < 1:
        raise ValueError(f"t_quantile needs 0 < p < 1 and df >= 1, got p={p}, df={df}")
    try:
        from scipy.stats import t
    except ImportError:
        if df == 1:
            return math.tan(math.pi * (p - 0.5))
        if df == 2:
            return (2 * p - 1) / math.sqrt(2 * p * (1 - p))
        z = NormalDist().inv_cdf(p)
        g = ((z**3 + z) / 4, (5 * z**5 + 16 * z**3 + 3 * z) / 96, (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384,
             (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160)
        return z + sum(gi / df ** (i + 1) for i, gi in enumerate(g))
    return float(t.ppf(p, df))


def seed_ci(per_seed_values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """Mean over training seeds of their per-seed values and its Student-t half-width (n - 1
    degrees of freedom); the half-width is NaN for a single seed, whose spread is unknown.

    Examples:
        >>> m, h = seed_ci([0.9, 1.0, 0.8])
        >>> round(m, 6), round(h, 4)
        (0.9, 0.2484)
        >>> seed_ci([0.7])
        (0.7, nan)
    """
    values = [float(v) for v in per_seed_values]
    if not values:
        raise ValueError("seed_ci of no seeds")
    if len(values) < 2:
        return values[0], float("nan")
    return mean_ci(values, confidence)


#: The metrics :func:`aggregate_seeds` gives a seed-level interval, with the episode field each averages.
SEED_METRICS = {"ASR": "success", "AS": "steps", "AR": "return"}


def aggregate_seeds(episodes_by_seed: Mapping[object, Sequence[Mapping[str, float]]], *,
                    reference_return: float | None = None, confidence: float = 0.95) -> dict:
    """:func:`aggregate` over the pooled episodes of every training seed, plus seed-level intervals.

    ``episodes_by_seed[seed]`` holds one seed's episodes (an ensemble of seeds is one key).
    Besides :func:`aggregate`'s ``{name: (mean, per-episode half-width)}`` and ``"episodes"``,
    returns ``"<name>_seed": (mean of the per-seed means, seed-level half-width)`` for ``ASR``,
    ``AS`` and (with ``reference_return``) ``AR``, by :func:`seed_ci`, and ``"seeds"``.

    Examples:
        >>> eps = {0: [{"success": 1.0, "steps": 20.0, "return": -4.0}, {"success": 1.0, "steps": 30.0, "return": -6.0}],
        ...        1: [{"success": 0.0, "steps": 80.0, "return": -12.0}, {"success": 1.0, "steps": 40.0, "return": -6.0}]}
        >>> agg = aggregate_seeds(eps, reference_return=-8.0)
        >>> agg["seeds"], agg["episodes"], agg["ASR"][0], agg["ASR_seed"][0], round(agg["ASR_seed"][1], 3)
        (2, 4, 0.75, 0.75, 3.177)
    """
    groups = [list(eps) for eps in episodes_by_seed.values()]
    if not any(groups):
        raise ValueError("aggregate_seeds of no episodes")
    groups = [g for g in groups if g]
    out = aggregate([e for g in groups for e in g], reference_return=reference_return)
    out["seeds"] = len(groups)
    for name, field in SEED_METRICS.items():
        if name == "AR" and reference_return is None:
            continue
        means = [sum(e[field] for e in g) / len(g) for g in groups]
        if name == "AR":
            means = [normalized_return(m, reference_return) for m in means]  # linear: the mean of per-episode AR
        out[f"{name}_seed"] = seed_ci(means, confidence)
    return out


def _pearson(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson's r (NaN for fewer than 2 pairs or a constant variable)."""
    n = len(x)
    if n < 2:
        return float("nan")
    mx, my = sum(x) / n, sum(y) / n
    sxy = sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True))
    sxx, syy = sum((a - mx) ** 2 for a in x), sum((b - my) ** 2 for b in y)
    return sxy / math.sqrt(sxx * syy) if sxx > 0 and syy > 0 else float("nan")


def return_steps_correlation(episodes: Mapping[str, Iterable[Mapping[str, float]]]) -> dict:
    """Pearson's r across episodes of ``"return"`` with ``"steps"``, per group and pooled.

    ``episodes[group]`` (e.g. a furniture, all methods' episodes on it) holds episode records.
    Returns ``{group: {"r": r, "episodes": n}, ..., "pooled": {...}}``; r is NaN where fewer than
    two episodes or a constant variable leave it undefined.

    Examples:
        >>> eps = {"stool": [{"return": 3.0, "steps": 10.0}, {"return": 1.0, "steps": 30.0}],
        ...        "square_table": [{"return": 2.0, "steps": 20.0}, {"return": 0.0, "steps": 80.0}]}
        >>> out = return_steps_correlation(eps)
        >>> out["stool"], round(out["pooled"]["r"], 4), out["pooled"]["episodes"]
        ({'r': -1.0, 'episodes': 2}, -0.9135, 4)
    """
    out, pooled = {}, []
    for group, eps in episodes.items():
        pairs = [(float(e["return"]), float(e["steps"])) for e in eps]
        pooled += pairs
        out[group] = {"r": _pearson([p[0] for p in pairs], [p[1] for p in pairs]), "episodes": len(pairs)}
    out["pooled"] = {"r": _pearson([p[0] for p in pooled], [p[1] for p in pooled]), "episodes": len(pooled)}
    return out
