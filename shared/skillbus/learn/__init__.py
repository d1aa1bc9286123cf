"""Learning: PI2, Bayesian-PI2, ILC, conditioning, CMA-ES and PI^BB, one roll-out (the Solver a worker runs), the
learning loop, the task check.

Modules: ``bbo``, ``check``, ``conditioning``, ``ensemble``, ``exploration``, ``ilc``, ``learner``, ``loop``, ``pi2``,
``pi2_learners``, ``rollout``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "ALGORITHMS": "learner",
    "BayesPI2": "pi2_learners",
    "CMAES": "bbo",
    "Conditioning": "conditioning",
    "EXPLORATIONS": "learner",
    "EnsembleCost": "ensemble",
    "Evaluator": "loop",
    "ILC": "ilc",
    "InProcessEvaluator": "loop",
    "LearnResult": "loop",
    "Learner": "learner",
    "LearnerParams": "learner",
    "LegCheck": "check",
    "PI2": "pi2_learners",
    "PIBB": "bbo",
    "PoseCheck": "check",
    "RolloutResult": "rollout",
    "TaskCheck": "check",
    "arms_fingerprint": "rollout",
    "arms_fingerprint_of": "rollout",
    "check_finite": "rollout",
    "check_task": "check",
    "combine": "ensemble",
    "commanded_trajectory": "rollout",
    "control_costs": "pi2",
    "cost_to_go": "pi2",
    "ensemble_rollout": "ensemble",
    "exploration_factor": "exploration",
    "fingerprint": "rollout",
    "heuristic_window": "pi2_learners",
    "imitate": "loop",
    "keep_flags": "loop",
    "learn": "loop",
    "make_learner": "learner",
    "pi2_update": "pi2",
    "projected_updates": "pi2",
    "relative_change": "learner",
    "rollout": "rollout",
    "rollout_probabilities": "pi2",
    "simulator": "rollout",
    "task_demos": "loop",
    "time_average": "pi2",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
