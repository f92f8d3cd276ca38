"""The registry of planners: the one place a name (``--method``) or a checkpoint (``--policy``)
becomes a planner, for every command.

It sits above everything it names (the reference planners, the look-ahead, the learned
policies and their checkpoints) so that none of them needs to know the others; the planner
protocol it hands out is :mod:`policies.planners.protocol`. Imports of torch-free modules
only: a command that flies a numpy policy never loads torch.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys
from pathlib import Path
from typing import Any

from policies.planners.protocol import Planner, StallGuard
from sim_bridge.world.mission import Mission

log = logging.getLogger("planner")


def guarded(planner: Any, mission: Mission, fallback: str | None, seed: int = 0) -> Planner:
    """``planner`` behind a :class:`StallGuard` with the reference planner ``fallback`` (a name
    from ``policies.planners.reference.PLANNERS``); None or "none": the planner alone."""
    planner = as_planner(planner, mission)
    if fallback in (None, "none") or isinstance(planner, StallGuard):
        return planner
    from policies.planners.reference import PLANNERS
    from policies.planners.reference import make_planner as make_reference

    if fallback not in PLANNERS:
        raise PlannerError(f"unknown fallback {fallback!r}; choose from none, {', '.join(sorted(PLANNERS))}")
    return StallGuard(planner, make_reference(fallback, seed=seed))


class PlannerError(ValueError):
    """A ``--method`` or ``--policy`` that names no usable planner; the CLI prints it as one line."""


def planner_names() -> list[str]:
    """Every name ``--method`` accepts: the reference planners, then the learned methods."""
    from policies.learner.methods import METHODS, MISSION_PLANNERS
    from policies.planners.reference import PLANNERS

    return [*sorted(PLANNERS), *MISSION_PLANNERS, *METHODS]


def _load_custom(spec: str) -> Any:
    """``package.module:Name`` or ``path/to/file.py:Name`` -> the object it names."""
    where, _, attr = spec.rpartition(":")
    try:
        if where.endswith(".py"):
            path = Path(where)
            if not path.is_file():
                raise PlannerError(f"{where}: no such file")
            mod_name = f"_planner_{path.stem}"
            loader = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(loader)  # type: ignore[arg-type]
            sys.modules[mod_name] = module
            loader.loader.exec_module(module)  # type: ignore[union-attr]
        else:
            module = importlib.import_module(where)
    except PlannerError:
        raise
    except Exception as exc:  # the user's code: any error is theirs, reported in one line
        raise PlannerError(f"cannot load planner {spec!r}: {exc.__class__.__name__}: {exc}") from None
    if not hasattr(module, attr):
        raise PlannerError(f"{where} has no {attr!r}")
    return getattr(module, attr)


def as_planner(obj: Any, mission: Mission) -> Planner:
    """A planner from a planner, or from a trained agent (numpy or torch), which flies greedily."""
    if hasattr(obj, "act"):
        return obj
    from policies.learner.policy import LearnedPlanner, PolicyMixin

    if isinstance(obj, PolicyMixin):
        return LearnedPlanner(obj, mission)
    raise TypeError(f"not a planner: {obj!r}")


def make_planner(
    mission: Mission, method: str | None = None, policy: str | Path | None = None, seed: int = 0
) -> tuple[Planner, dict[str, Any]]:
    """The planner a command flies, and what it is: ``{"method": ..., "policy": path or None}``.

    ``method``: a reference planner, a learned method (its shipped checkpoint for ``mission``
    unless ``policy`` is given) or ``MODULE:NAME`` / ``FILE.py:NAME`` naming a planner class,
    factory or instance (a class or factory is called with ``mission`` and ``seed`` if it
    takes them). ``policy``: a checkpoint; it must have been trained for ``mission``
    (:class:`~policies.learner.errors.CheckpointError` otherwise). No argument: the mission's shipped
    HDWDRL policy.
    """
    from policies.learner.methods import METHODS
    from policies.planners.reference import PLANNERS
    from policies.planners.reference import make_planner as make_reference

    if method is not None and ":" in method:
        if policy is not None:
            raise PlannerError("give --method MODULE:NAME or --policy, not both")
        obj = _load_custom(method)
        if isinstance(obj, type) or (callable(obj) and not hasattr(obj, "act")):
            obj = _call_factory(obj, mission, seed)
        if not hasattr(obj, "act"):
            raise PlannerError(f"{method!r} is not a planner (it has no act(view) method)")
        return obj, {"method": getattr(obj, "name", method), "policy": None}
    if method in PLANNERS:
        if policy is not None:
            raise PlannerError(f"--method {method} is a reference planner; it takes no --policy")
        return make_reference(method, seed=seed), {"method": method, "policy": None}
    if method == "lookahead":
        from policies.learner.lookahead import LookaheadPlanner, base_from

        base = None if policy is None else base_from(mission, policy)
        return LookaheadPlanner(mission, base=base, seed=seed), {"method": method, "policy": policy and str(policy)}
    if method is not None and method not in METHODS:
        raise PlannerError(f"unknown method {method!r}; choose from {', '.join(planner_names())} or MODULE:NAME")
    # The numpy policy: importing torch would be most of a command's time (policies/learner/policy.py).
    from policies.learner import checkpoint
    from policies.learner.policy import LearnedPlanner

    path = policy or checkpoint.shipped(mission, method or "hdwdrl")
    if policy is not None and checkpoint.is_general(policy):
        return _general(mission, policy, method)
    if policy is None and not checkpoint.paths(path)[0].exists():
        if method in (None, "hdwdrl") and checkpoint.paths(checkpoint.shipped_general())[0].exists():
            log.info("no shipped hdwdrl policy for mission '%s': flying the general policy (any mission)",
                     mission.mission.name)  # fmt: skip
            return _general(mission, checkpoint.shipped_general(), method)
        raise PlannerError(f"no shipped {method} policy for mission '{mission.mission.name}'; give --policy PATH")
    agent, info = checkpoint.load_policy(path, mission)
    if method is not None and method != info["method"]:
        raise PlannerError(f"{path} is a {info['method']} policy, not {method}")
    return LearnedPlanner(agent, mission), {"method": info["method"], "policy": str(path)}


def _general(mission: Mission, path: str | Path, method: str | None) -> tuple[Planner, dict[str, Any]]:
    """The mission-agnostic HDWDRL policy at ``path`` as a planner for ``mission``."""
    from policies.learner import checkpoint
    from policies.learner.general_policy import GeneralPlanner

    if method not in (None, "hdwdrl"):
        raise PlannerError(f"{path} is the general hdwdrl policy, not {method}")
    policy, _ = checkpoint.load_general(path)
    return GeneralPlanner(policy, mission), {"method": "hdwdrl", "policy": str(path), "general": True}


def _call_factory(factory: Any, mission: Mission, seed: int) -> Any:
    """Call a user's planner class or factory with the arguments it declares (mission, seed)."""
    import inspect

    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        params = {}
    kwargs = {k: v for k, v in (("mission", mission), ("seed", seed)) if k in params}
    try:
        return factory(**kwargs)
    except Exception as exc:
        raise PlannerError(f"cannot create planner {factory!r}: {exc.__class__.__name__}: {exc}") from None
