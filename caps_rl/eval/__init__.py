"""Closed-loop evaluation: Bench2Drive-style metrics, drivers, suite runs (docs/design.md, "Metrics").

- ``metrics``: ``EpisodeLog`` and pure metric functions (RC, IP, DS, success, TTC, comfort, ...),
  ``aggregate`` for suite scores overall and per family.
- ``policies``: the ``Driver`` protocol, ``ExpertDriver``, ``IDMDriver``, ``ConstantVelocityDriver``
  and the ``make_driver`` registry (``checkpoint`` slot for the learned planner).
- ``rollout``: ``run_episode(spec, driver) -> EpisodeLog``, ``run_lockstep``, ``EpisodeRun``.
- ``closed_loop``: ``run_suite(specs, policy, workers)``, ``eval_specs`` (a suite's scenarios).
- ``report``: ``evaluate(cfg)`` (what scripts/evaluate.py runs), the table and the atomic JSON.
- ``config``: ``EvaluateConfig``, the typed schema of configs/evaluate.yaml.
"""

from caps_rl.eval.closed_loop import run_suite
from caps_rl.eval.metrics import EpisodeLog, aggregate, episode_metrics
from caps_rl.eval.policies import (
    POLICIES,
    ConstantVelocityDriver,
    Driver,
    ExpertDriver,
    IDMDriver,
    make_driver,
    register_checkpoint_loader,
    register_driver,
)
from caps_rl.eval.rollout import run_episode

__all__ = [
    "POLICIES",
    "ConstantVelocityDriver",
    "Driver",
    "EpisodeLog",
    "ExpertDriver",
    "IDMDriver",
    "aggregate",
    "episode_metrics",
    "make_driver",
    "register_checkpoint_loader",
    "register_driver",
    "run_episode",
    "run_suite",
]
