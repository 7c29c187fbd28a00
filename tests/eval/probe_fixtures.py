"""Shared by the probe, recording and gallery tests: a tiny stage I model and one recorded crash."""

from __future__ import annotations

from dataclasses import asdict


def tiny_stage1(path):
    """An untrained (but deterministic) small stage I model saved as the trainer saves stage1.pt."""
    import torch

    from caps_rl.checkpoint import save_checkpoint
    from caps_rl.models.decoder import DecoderConfig
    from caps_rl.models.encoder import EncoderConfig
    from caps_rl.models.planner import Stage1Config, Stage1Model
    from caps_rl.models.vq import VQConfig

    torch.manual_seed(0)
    cfg = Stage1Config(
        encoder=EncoderConfig(
            d_model=16,
            n_heads=2,
            n_layers=1,
            subgraph_layers=1,
            dim_feedforward=32,
            use_future=True,
        ),
        decoder=DecoderConfig(hidden=16, target_hidden=16, n_top_targets=4),
        vq=VQConfig(n_codes=8, restart_buffer=64, recon_hidden=16),
    )
    model = Stage1Model(cfg)
    save_checkpoint(path, {"stage1_cfg": asdict(cfg), "stage1": model.state_dict(), "round": 0})
    return path


def stalled_spec():
    """A stalled car ahead: constant velocity runs into it after about 4 s (a short episode)."""
    from caps_rl.sim.scenarios import quick

    return next(s for s in quick() if s.family == "stalled_vehicle")
