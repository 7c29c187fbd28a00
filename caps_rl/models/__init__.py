"""CAPS models: VectorNet encoder, TNT planner decoder, VQ / FSQ clustering module, stage I/II models."""

from caps_rl.models.decoder import (
    DecoderConfig,
    TNTDecoder,
    TNTOutput,
    average_displacement_error,
    build_candidates,
    collision_mask,
    constant_velocity_forecast,
    contingency_masks,
    offroad_mask,
    select_trajectory,
)
from caps_rl.models.encoder import EncoderConfig, PolylineSubgraph, VectorNetEncoder
from caps_rl.models.fsq import FiniteScalarQuantizer, FSQConfig
from caps_rl.models.planner import (
    PLANNER_IN_KEYS,
    STAGE1_VARIANTS,
    Planner,
    PlannerConfig,
    PlannerPolicy,
    Stage1Config,
    Stage1Model,
    Stage2Model,
    cluster_ids,
    codebook_stats,
)
from caps_rl.models.vq import VectorQuantizer, VQConfig, VQOutput, code_usage

__all__ = [
    "PLANNER_IN_KEYS",
    "STAGE1_VARIANTS",
    "DecoderConfig",
    "EncoderConfig",
    "FSQConfig",
    "FiniteScalarQuantizer",
    "Planner",
    "PlannerConfig",
    "PlannerPolicy",
    "PolylineSubgraph",
    "Stage1Config",
    "Stage1Model",
    "Stage2Model",
    "TNTDecoder",
    "TNTOutput",
    "VQConfig",
    "VQOutput",
    "VectorNetEncoder",
    "VectorQuantizer",
    "average_displacement_error",
    "build_candidates",
    "cluster_ids",
    "code_usage",
    "codebook_stats",
    "collision_mask",
    "constant_velocity_forecast",
    "contingency_masks",
    "offroad_mask",
    "select_trajectory",
]
