"""The two CAPS models, cluster labelling and the TorchRL policy wrapper.

- ``Stage1Model``: encoder with the hindsight futures -> quantiser on the ego token (the VQ, or FSQ
  with ``quantizer="fsq"``) -> the quantised token is the decoder's context -> TNT reconstructs the
  ego future. Its code ids are the clusters.
- ``Planner`` (alias ``Stage2Model``): encoder on past-only inputs -> TNT -> plan; the per-sample
  imitation loss is returned for PER priorities and CAPS importance weights.
- ``cluster_ids``: deterministic code ids of a batch of scenes.
- ``PlannerPolicy``: a ``TensorDictModuleBase`` writing the plan ``[15, 4]`` as ``action``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from caps_rl.models.decoder import DecoderConfig, TNTDecoder, TNTOutput
from caps_rl.models.encoder import EncoderConfig, VectorNetEncoder
from caps_rl.models.fsq import FiniteScalarQuantizer, FSQConfig
from caps_rl.models.rvq import ResidualQuantizer, RVQConfig
from caps_rl.models.vq import VectorQuantizer, VQConfig, code_usage

# The stage I quantisers: the VQ-VAE codebook of the paper, or finite scalar quantisation (FSQ).
QUANTIZERS = ("vq", "fsq", "rvq")  # rvq: the two-level codebook (outer x inner codes)

# Scene keys a past-only planner reads (everything else in a sample is label, hindsight or meta).
PLANNER_IN_KEYS = (
    "ego_past",
    "agents_past",
    "agents_past_mask",
    "agents_mask",
    "map",
    "map_mask",
    "route",
    "route_mask",
)
STAGE1_EXTRA_KEYS = (
    "ego_future",
    "ego_future_mask",
    "agents_future",
    "agents_future_mask",
    "expert_plan",  # the ego future of stage I with future="expert"
)
# What stage I encodes as the ego's future and reconstructs: the executed hindsight trajectory (the
# paper's) or the privileged expert's plan at that state (what the expert would do: after round 0
# about half a continual buffer is learner-driven, while the critical moment is the expert's).
STAGE1_FUTURES = ("hindsight", "expert")

# Stage I context variants: the CAPS default and the paper's ablations.
STAGE1_VARIANTS = {
    "caps": {},
    "no_agents": {"use_agents": False},
    "no_agents_map": {"use_agents": False, "use_map": False},
}


def _check_keys(cls, data, name: str) -> dict:
    if not isinstance(data, dict):
        raise ValueError(f"{name} must be a dict or {cls.__name__}, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{name} has unknown keys {unknown}; valid: {sorted(known)}")
    return dict(data)


def _from_dict(cls, data, name: str):
    """Dataclass from a dict (e.g. a checkpoint's config); unknown keys are an error naming them."""
    if isinstance(data, cls):
        return data
    return cls(**_check_keys(cls, data, name))


def _check_weight(name: str, value) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{name} must be a number >= 0, got {value!r}")


def _check_type(name: str, value, kind) -> None:
    if not isinstance(value, kind):
        raise ValueError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")


@dataclass
class Stage1Config:
    """Stage I: encoder (with futures), decoder, quantiser, and the quantiser's loss weight.

    ``quantizer``: ``vq`` (the codebook of ``vq``) or ``fsq`` (the grid of ``fsq.levels``); the
    other one's settings are kept but unused. A config saved before FSQ existed has neither key
    and loads as ``vq``.
    """

    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig(use_future=True))
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    vq: VQConfig = field(default_factory=VQConfig)
    vq_weight: float = 1.0  # weight of the quantiser's loss (VQ or FSQ) in stage I's total
    quantizer: str = "vq"  # vq | fsq | rvq
    fsq: FSQConfig = field(default_factory=FSQConfig)
    rvq: RVQConfig = field(
        default_factory=RVQConfig
    )  # quantizer=rvq: codes per level (vq settings)
    future: str = "hindsight"  # the ego future encoded and reconstructed: hindsight | expert
    # conditional VQ: the decoder also gets a past-only context token (stop-gradient; its own
    # past-only encoder learns it by predicting the future alone), so the code is free to carry
    # what the past does not predict (the brake, the cut-in, the swerve) instead of speed and lane
    conditional: bool = False

    def __post_init__(self) -> None:
        if self.future not in STAGE1_FUTURES:
            raise ValueError(
                f"Stage1Config.future must be one of {list(STAGE1_FUTURES)}, got {self.future!r}"
            )
        if not isinstance(self.conditional, bool):
            raise ValueError(f"Stage1Config.conditional must be a bool, got {self.conditional!r}")
        _check_type("Stage1Config.encoder", self.encoder, EncoderConfig)
        _check_type("Stage1Config.decoder", self.decoder, DecoderConfig)
        _check_type("Stage1Config.vq", self.vq, VQConfig)
        _check_type("Stage1Config.fsq", self.fsq, FSQConfig)
        _check_type("Stage1Config.rvq", self.rvq, RVQConfig)
        if self.quantizer not in QUANTIZERS:
            raise ValueError(
                f"Stage1Config.quantizer must be one of {list(QUANTIZERS)}, got {self.quantizer!r}"
            )
        if not self.encoder.use_future:
            raise ValueError(
                "Stage1Config.encoder.use_future must be True (stage I sees the futures)"
            )
        _check_weight("Stage1Config.vq_weight", self.vq_weight)

    @property
    def n_codes(self) -> int:
        """Codes of the configured quantiser (the number of clusters it labels)."""
        if self.quantizer == "rvq":
            return self.rvq.n_codes
        return self.fsq.n_codes if self.quantizer == "fsq" else self.vq.n_codes

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Stage1Config:
        """Inverse of ``to_dict`` (e.g. from a checkpoint); unknown keys raise ValueError."""
        data = _check_keys(cls, data, "Stage1Config")
        parts = {
            "encoder": (EncoderConfig, "Stage1Config.encoder"),
            "decoder": (DecoderConfig, "Stage1Config.decoder"),
            "vq": (VQConfig, "Stage1Config.vq"),
            "fsq": (FSQConfig, "Stage1Config.fsq"),
            "rvq": (RVQConfig, "Stage1Config.rvq"),
        }
        for key, (kind, name) in parts.items():
            if key in data:
                data[key] = _from_dict(kind, data[key], name)
        return cls(**data)

    @classmethod
    def variant(cls, name: str, **kwargs) -> Stage1Config:
        """``caps``, ``no_agents`` or ``no_agents_map`` (context removed from the stage I encoder)."""
        if name not in STAGE1_VARIANTS:
            raise ValueError(f"unknown stage I variant {name!r}; valid: {sorted(STAGE1_VARIANTS)}")
        cfg = cls(**kwargs)
        cfg.encoder = replace(cfg.encoder, use_future=True, **STAGE1_VARIANTS[name])
        return cfg


@dataclass
class PlannerConfig:
    """Stage II planner: past-only encoder and the TNT decoder."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    target_key: str = "expert_plan"  # the imitation label

    def __post_init__(self) -> None:
        _check_type("PlannerConfig.encoder", self.encoder, EncoderConfig)
        _check_type("PlannerConfig.decoder", self.decoder, DecoderConfig)
        if self.encoder.use_future:
            raise ValueError(
                "PlannerConfig.encoder.use_future must be False (a planner never sees hindsight)"
            )
        if not isinstance(self.target_key, str) or not self.target_key:
            raise ValueError(
                f"PlannerConfig.target_key must be a non-empty str, got {self.target_key!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PlannerConfig:
        """Inverse of ``to_dict`` (e.g. from a checkpoint); unknown keys raise ValueError."""
        data = _check_keys(cls, data, "PlannerConfig")
        if "encoder" in data:
            data["encoder"] = _from_dict(EncoderConfig, data["encoder"], "PlannerConfig.encoder")
        if "decoder" in data:
            data["decoder"] = _from_dict(DecoderConfig, data["decoder"], "PlannerConfig.decoder")
        return cls(**data)


def _weighted_mean(per_sample: Tensor, weights: Tensor | None) -> Tensor:
    if weights is None:
        return per_sample.mean()
    weights = weights.reshape(-1).to(per_sample)
    if weights.shape != per_sample.shape:
        raise ValueError(
            f"weights have shape {tuple(weights.shape)}, expected {tuple(per_sample.shape)}"
        )
    return (weights * per_sample).mean()


def make_quantizer(cfg: Stage1Config) -> VectorQuantizer | FiniteScalarQuantizer:
    """The quantiser of a stage I config on its ego token (``d_model``)."""
    if cfg.quantizer == "fsq":
        return FiniteScalarQuantizer(cfg.encoder.d_model, cfg.fsq)
    if cfg.quantizer == "rvq":
        return ResidualQuantizer(cfg.encoder.d_model, cfg.vq, cfg.rvq)
    return VectorQuantizer(cfg.encoder.d_model, cfg.vq)


class Stage1Model(nn.Module):
    """Generative planner through the quantiser's bottleneck; its codes cluster the samples.

    ``self.vq`` is the quantiser, a ``VectorQuantizer`` or a ``FiniteScalarQuantizer`` (the
    attribute keeps its name so that the weights of runs saved before FSQ load as they are).
    """

    def __init__(self, cfg: Stage1Config | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or Stage1Config()
        self.encoder = VectorNetEncoder(cfg.encoder)
        self.vq = make_quantizer(cfg)
        self.decoder = TNTDecoder(cfg.encoder.d_model, cfg.decoder)
        if cfg.conditional:
            d = cfg.encoder.d_model
            past = replace(cfg.encoder, use_future=False, use_agents=True, use_map=True)
            self.context_encoder = VectorNetEncoder(past)
            self.context_decoder = TNTDecoder(d, cfg.decoder)
            self.fuse = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, d))

    def _with_future(self, td: TensorDictBase) -> TensorDictBase:
        """``td`` whose ego future is the one stage I encodes and reconstructs (``cfg.future``)."""
        if self.cfg.future == "hindsight":
            return td
        plan = td.get("expert_plan")
        out = td.copy()  # shallow: only the two entries below are replaced
        out.set("ego_future", plan)
        out.set(
            "ego_future_mask", torch.ones(plan.shape[:-1], dtype=torch.bool, device=plan.device)
        )
        return out

    def encode(self, td: TensorDictBase) -> Tensor:
        """``z_e^ego [B, d]``."""
        return self.encoder.encode_ego(self._with_future(td))

    def _context(self, z_q: Tensor, td: TensorDictBase) -> tuple[Tensor, Tensor | None]:
        """The decoder's context: the quantised token, or (conditional) the token fused with the
        stop-gradient past-only token; and the past-only token (None unless conditional)."""
        if not self.cfg.conditional:
            return z_q, None
        past = self.context_encoder.encode_ego(td)
        return self.fuse(torch.cat([past.detach(), z_q], -1)), past

    def forward(self, td: TensorDictBase, weights: Tensor | None = None) -> dict[str, Tensor]:
        """Losses (``loss`` is what to back-propagate) and the batch's ``codes [B]``."""
        td = self._with_future(td)
        z_e = self.encoder.encode_ego(td)
        vq = self.vq(z_e)
        gt, gt_mask = td.get("ego_future"), td.get("ego_future_mask")
        ctx, past = self._context(vq.z_q, td)
        parts = self.decoder.loss(ctx, td, gt, gt_mask)
        planner = _weighted_mean(parts["total"], weights)
        extra = {}
        if past is not None:  # the past-only token learns to predict the future on its own
            context_loss = _weighted_mean(
                self.context_decoder.loss(past, td, gt, gt_mask)["total"], weights
            )
            planner = planner + context_loss
            extra["context_loss"] = context_loss.detach()
        out = {
            **extra,
            "loss": planner + self.cfg.vq_weight * vq.loss,
            "planner_loss": planner.detach(),
            "vq_loss": vq.loss.detach(),
            "vq_recon": vq.recon.detach(),
            "vq_codebook": vq.codebook.detach(),
            "vq_commitment": vq.commitment.detach(),
            "perplexity": vq.perplexity,
            "live_codes": torch.tensor(self.vq.live_codes),
            "restarts": torch.tensor(self.vq.restarts),
            "per_sample_loss": parts["total"].detach(),
            "codes": vq.codes,
        }
        out.update({f"tnt_{k}": v.detach().mean() for k, v in parts.items() if k != "total"})
        return out

    @torch.no_grad()
    def assign(self, td: TensorDictBase) -> Tensor:
        """Code ids ``[B]`` (int64) of the current weights; no state is touched."""
        return self.vq.assign(self.encode(td))

    @torch.no_grad()
    def reconstruct(self, td: TensorDictBase) -> TNTOutput:
        """The decoder's plan from the quantised token (what stage I learns to reproduce)."""
        td = self._with_future(td)
        z_q = self.vq.code_vectors(self.vq.assign(self.encoder.encode_ego(td)))
        ctx, _ = self._context(z_q, td)
        return self.decoder.decode(ctx, td)


class Planner(nn.Module):
    """Stage II planner: scene (past only) -> plan ``[B, 15, 4]``."""

    def __init__(self, cfg: PlannerConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or PlannerConfig()
        self.encoder = VectorNetEncoder(cfg.encoder)
        self.decoder = TNTDecoder(cfg.encoder.d_model, cfg.decoder)

    def forward(self, td: TensorDictBase, weights: Tensor | None = None) -> dict[str, Tensor]:
        """Imitation losses; ``per_sample_loss [B]`` feeds PER priorities, ``weights`` are IS weights."""
        ctx = self.encoder.encode_ego(td)
        key = self.cfg.target_key
        gt = td.get(key)
        mask_key = f"{key}_mask"
        gt_mask = td.get(mask_key) if mask_key in td.keys() else None
        parts = self.decoder.loss(ctx, td, gt, gt_mask)
        out = {
            "loss": _weighted_mean(parts["total"], weights),
            "per_sample_loss": parts["total"].detach(),
        }
        out.update({f"tnt_{k}": v.detach().mean() for k, v in parts.items() if k != "total"})
        return out

    @torch.inference_mode()
    def decode(self, td: TensorDictBase) -> TNTOutput:
        return self.decoder.decode(self.encoder.encode_ego(td), td)

    @torch.inference_mode()
    def plan(self, td: TensorDictBase) -> Tensor:
        """The selected plan ``[B, 15, 4]`` (x, y, heading, speed; ego frame) after contingency masks."""
        return self.decode(td).plan


Stage2Model = Planner


@torch.no_grad()
def cluster_ids(model: Stage1Model, td: TensorDictBase, batch_size: int = 1024) -> Tensor:
    """CAPS cluster ids ``int16 [B]`` of a scene batch, computed in eval mode, chunk by chunk."""
    if td.batch_dims != 1:
        raise ValueError(
            f"cluster_ids expects a scene TensorDict with batch dims [B], got {td.batch_size}"
        )
    if not isinstance(batch_size, int) or batch_size <= 0:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    was_training = model.training
    model.eval()
    try:
        device = next(model.parameters()).device
        keys = PLANNER_IN_KEYS + STAGE1_EXTRA_KEYS
        out = [
            model.assign(td[i : i + batch_size].select(*keys, strict=False).to(device))
            for i in range(0, td.batch_size[0], batch_size)
        ]
    finally:
        model.train(was_training)
    if not out:
        return torch.zeros(0, dtype=torch.int16)
    return torch.cat(out).to(torch.int16)


def codebook_stats(model: Stage1Model, codes: Tensor) -> dict[str, float]:
    """Perplexity and distinct codes of a set of ids, and the quantiser's live codes / restarts."""
    perplexity, used = code_usage(codes, model.vq.n_codes)
    return {
        "perplexity": perplexity,
        "used_codes": used,
        "live_codes": model.vq.live_codes,
        "restarts": model.vq.restarts,
    }


class PlannerPolicy(TensorDictModuleBase):
    """Policy for a TorchRL env whose action is the plan: writes ``action [*batch, 15, 4]``.

    Reads the scene keys from the root (or from ``scene_key`` when the env nests them); any batch
    shape works, including the unbatched ``[]`` of a single env.
    """

    def __init__(self, planner: Planner, scene_key: str | tuple | None = None, out_key="action"):
        super().__init__()
        if not isinstance(planner, Planner):
            raise ValueError(f"PlannerPolicy needs a Planner, got {type(planner).__name__}")
        self.planner = planner
        self.scene_key = scene_key
        prefix = (
            ()
            if scene_key is None
            else ((scene_key,) if isinstance(scene_key, str) else tuple(scene_key))
        )
        self.in_keys = [prefix + (k,) if prefix else k for k in PLANNER_IN_KEYS]
        self.out_keys = [out_key]

    @torch.inference_mode()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        scene = tensordict if self.scene_key is None else tensordict.get(self.scene_key)
        batch = scene.batch_size
        flat = scene.select(*PLANNER_IN_KEYS).reshape(-1)
        device = next(self.planner.parameters()).device
        plan = self.planner.plan(flat.to(device))
        tensordict.set(
            self.out_keys[0], plan.reshape(*batch, *plan.shape[1:]).to(scene.device or device)
        )
        return tensordict


__all__ = [
    "PLANNER_IN_KEYS",
    "QUANTIZERS",
    "STAGE1_EXTRA_KEYS",
    "STAGE1_VARIANTS",
    "Planner",
    "PlannerConfig",
    "PlannerPolicy",
    "Stage1Config",
    "Stage1Model",
    "Stage2Model",
    "cluster_ids",
    "codebook_stats",
    "make_quantizer",
]
