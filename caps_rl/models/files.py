"""Planner and stage I checkpoint files: what a checkpoint holds of a model, and the checked loaders.

A planner file is ``planner_entries(planner)`` (format ``caps-rl-planner/1``: the config as a dict
and the weights) merged into any checkpoint dict; a stage I file holds ``stage1_cfg`` + ``stage1``.
The loaders read through `caps_rl.checkpoint.load_checkpoint` (weights only: nothing in a file
runs) and turn every way a file can be wrong into a one-line `CheckpointError` naming it.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from typing import Any

import torch

from caps_rl.checkpoint import CheckpointError, load_checkpoint, reading, require_keys
from caps_rl.models.decoder import DecoderConfig
from caps_rl.models.encoder import EncoderConfig
from caps_rl.models.fsq import FSQConfig
from caps_rl.models.planner import Planner, PlannerConfig, Stage1Config, Stage1Model
from caps_rl.models.rvq import RVQConfig
from caps_rl.models.vq import VQConfig
from caps_rl.sim.contract import FUTURE_STEPS
from caps_rl.sim.perception import perception_kwargs

PLANNER_FORMAT = "caps-rl-planner/1"


def _decoder_config(d: dict) -> DecoderConfig:
    """`DecoderConfig` back from its dict (a saved tuple comes back as a list)."""
    dec = dict(d)
    dec["offroad_check_steps"] = tuple(
        dec.get("offroad_check_steps", DecoderConfig.offroad_check_steps)
    )
    return DecoderConfig(**dec)


def planner_config_from_dict(d: dict):
    """`PlannerConfig` back from `dataclasses.asdict` (as stored in checkpoints)."""
    return PlannerConfig(
        encoder=EncoderConfig(**d["encoder"]),
        decoder=_decoder_config(d["decoder"]),
        target_key=d.get("target_key", "expert_plan"),
    )


def stage1_config_from_dict(d: dict):
    """`Stage1Config` back from `dataclasses.asdict` (one saved before FSQ: the VQ quantiser)."""
    return Stage1Config(
        encoder=EncoderConfig(**d["encoder"]),
        decoder=_decoder_config(d["decoder"]),
        vq=VQConfig(**d["vq"]),
        vq_weight=d.get("vq_weight", 1.0),
        quantizer=d.get("quantizer", "vq"),
        fsq=FSQConfig(**d["fsq"]) if d.get("fsq") is not None else FSQConfig(),
        rvq=RVQConfig(**d["rvq"]) if d.get("rvq") is not None else RVQConfig(),
        future=d.get("future", "hindsight"),  # saved before the designs existed: the paper's
        conditional=d.get("conditional", False),
    )


def planner_entries(planner) -> dict[str, Any]:
    """The entries of a checkpoint dict that `load_planner` reads (merge them into any checkpoint)."""
    return {
        "format": PLANNER_FORMAT,
        "planner_cfg": asdict(planner.cfg),
        "planner": {k: v.detach().cpu() for k, v in planner.state_dict().items()},
    }


def load_planner(path: str | os.PathLike, map_location: str | torch.device = "cpu"):
    """The `Planner` of a checkpoint written with `planner_entries` (train_offline, the trainer), in eval mode.

    Read with `caps_rl.checkpoint.load_checkpoint` (weights_only: nothing in the file runs). Every way
    the file can be wrong (missing, not a checkpoint, truncated, a stage I file, a config or weights
    that do not fit this version's scene contract) is a one-line `CheckpointError` naming the file.
    """
    what = "planner checkpoint"
    ckpt = load_checkpoint(path, what=what, map_location=map_location)
    if ckpt.get("format") != PLANNER_FORMAT:
        if "stage1" in ckpt and "planner" not in ckpt:
            problem = (
                "a stage I checkpoint (stage1_cfg + stage1), not a planner: give the planner.pt "
                "next to it or a train_offline checkpoint.pt"
            )
        else:
            problem = (
                f"not a caps-rl planner checkpoint: format {ckpt.get('format')!r}, "
                f"expected {PLANNER_FORMAT!r}"
            )
        raise CheckpointError(path, what, problem)
    return _checked_model(ckpt, path, what, "planner", planner_config_from_dict, Planner)


def trained_perception_entry(perception: str, noise) -> dict:
    """What a planner file records of the perception it was trained under (``trained_perception``
    reads it back): the mode and, under noise, the noise parameters."""
    return {"perception": "privileged", **perception_kwargs(perception, noise)}


def trained_perception(path: str | os.PathLike) -> dict | None:
    """``{"perception": mode, "noise": {...}}`` the planner of a trainer's ``planner.pt`` was
    trained under, or None for a file that does not say (train_offline, runs before 2026-12-17)."""
    value = load_checkpoint(path, what="planner checkpoint").get("trained_perception")
    return dict(value) if isinstance(value, dict) else None


def _checked_model(ckpt: dict, path, what: str, key: str, config_from_dict, cls):
    """``cls`` built from ``ckpt[key + "_cfg"]`` with the weights ``ckpt[key]``, in eval mode; a
    config or weights that do not fit (this caps-rl's scene contract) are a CheckpointError."""
    require_keys(ckpt, (f"{key}_cfg", key), path, what)
    with reading(path, f"{what}: its {key}_cfg"):
        cfg = config_from_dict(ckpt[f"{key}_cfg"])
    problem = scene_contract_mismatch(cfg)
    if problem:
        raise CheckpointError(path, what, f"does not fit this caps-rl's scene contract: {problem}")
    with reading(path, f"{what}: its {key}_cfg"):
        model = cls(cfg)
    weights = ckpt[key]
    if not isinstance(weights, dict):
        raise CheckpointError(path, what, f"its {key} weights are a {type(weights).__name__}")
    problem = _weights_mismatch(model.state_dict(), weights)
    if problem:
        raise CheckpointError(
            path, what, f"its weights do not fit its config and this caps-rl's scene: {problem}"
        )
    with reading(path, what):
        model.load_state_dict(weights)
    return model.eval()


def load_stage1(path: str | os.PathLike, map_location: str | torch.device = "cpu"):
    """The `Stage1Model` of a stage I file (the trainer's ``stage1.pt``, or a train_offline
    ``checkpoint.pt`` that holds ``stage1_cfg`` + ``stage1``), in eval mode.

    Read like `load_planner` (weights_only, nothing in the file runs); every way the file can be
    wrong is a one-line `CheckpointError` naming the file.
    """
    what = "stage I checkpoint"
    ckpt = load_checkpoint(path, what=what, map_location=map_location)
    if ckpt.get("stage1") is None and ckpt.get("format") == PLANNER_FORMAT:
        raise CheckpointError(
            path,
            what,
            "a planner checkpoint without a stage I model (its sampler has no stage I): "
            "give the stage1.pt of a CAPS run",
        )
    return _checked_model(ckpt, path, what, "stage1", stage1_config_from_dict, Stage1Model)


def scene_contract_mismatch(cfg) -> str | None:
    """What of a `PlannerConfig` contradicts the scene contract (caps_rl.sim.scene), or None."""
    dec = cfg.decoder
    if dec.future_steps != FUTURE_STEPS:
        return (
            f"decoder.future_steps={dec.future_steps}, the scene's plans have {FUTURE_STEPS} steps"
        )
    bad = [s for s in dec.offroad_check_steps if not 0 <= s < FUTURE_STEPS]
    if bad:
        return f"decoder.offroad_check_steps has {bad[0]}, outside the {FUTURE_STEPS} plan steps"
    return None


def _weights_mismatch(expected: dict, saved: dict) -> str | None:
    """The first entry whose presence or shape differs between a model's state_dict and a file's."""
    for key, want in expected.items():
        have = saved.get(key)
        if have is None:
            return f"no entry {key!r}"
        if not isinstance(have, torch.Tensor) or tuple(have.shape) != tuple(want.shape):
            shape = list(have.shape) if isinstance(have, torch.Tensor) else type(have).__name__
            return f"{key} is {shape} in the file, {list(want.shape)} here"
    extra = sorted(set(saved) - set(expected))
    if extra:
        return f"unexpected entry {extra[0]!r}"
    return None
