"""The schema's defaults are the yaml's: a Python caller (``to_config({...})``, ``ContinualTrainer``)
and the command line get the same run.

One group differs on purpose, and only in these keys: ``model``'s sizes are the models' library
defaults (``EncoderConfig()`` and the rest: the paper-sized model ``bench_collect model=full``
measures), and configs/continual_train.yaml sets the default run's small model over them. The list
is pinned, so a new difference anywhere fails here.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from omegaconf import OmegaConf

from caps_rl.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
MODEL_SIZES = {  # the default run's model (the yaml) over the library's (the dataclasses)
    "model.decoder.hidden",
    "model.decoder.map_point_stride",
    "model.decoder.n_top_targets",
    "model.decoder.target_hidden",
    "model.encoder.d_model",
    "model.encoder.dim_feedforward",
    "model.encoder.n_layers",
    "model.encoder.subgraph_layers",
    "model.fsq.live_window",
    "model.vq.dead_after",
    "model.vq.init_batches",
    "model.vq.n_codes",  # the yaml interpolates ${sampler.num_clusters}: the same 64
}


def _differences(schema: dict, given: dict, prefix: str = "") -> dict[str, tuple]:
    """Dotted key -> (schema default, yaml value) for every key the yaml sets to another value;
    a yaml key the schema lacks is a difference too."""
    out = {}
    for key, value in given.items():
        name = f"{prefix}{key}"
        if key not in schema:
            out[name] = ("<missing>", value)
        elif isinstance(value, dict) and isinstance(schema[key], dict):
            out.update(_differences(schema[key], value, name + "."))
        elif schema[key] != value and not (
            isinstance(value, list) and list(schema[key] or []) == value
        ):
            out[name] = (schema[key], value)
    return out


def test_the_schema_defaults_are_the_yamls():
    given = yaml.safe_load((ROOT / "configs" / "continual_train.yaml").read_text())
    for hydra_only in ("defaults", "hydra"):
        given.pop(hydra_only, None)
    schema = OmegaConf.to_container(OmegaConf.structured(TrainConfig))
    diff = _differences(schema, given)
    assert set(diff) == MODEL_SIZES, {k: v for k, v in diff.items() if k not in MODEL_SIZES}


def test_the_comparison_sees_a_changed_default():
    given = {"eval": {"final_suite": "val", "limit": 11}, "stage2": {"steps": 300}, "nope": 1}
    schema = {"eval": {"final_suite": "bench220", "limit": 11}, "stage2": {"steps": 300}}
    assert _differences(schema, given) == {
        "eval.final_suite": ("bench220", "val"),
        "nope": ("<missing>", 1),
    }
