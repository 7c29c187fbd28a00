"""Config validation, the table and the atomic JSON writer (no rollouts)."""

from __future__ import annotations

import json
import math
import os

import pytest
from omegaconf import OmegaConf

from caps_rl.checkpoint import write_json_atomic
from caps_rl.eval import metrics as m
from caps_rl.eval.config import EvaluateConfig, unknown_override_keys, validate
from caps_rl.eval.report import format_table


def cfg(**kw):
    c = OmegaConf.structured(EvaluateConfig)
    for k, v in kw.items():
        c[k] = v
    return c


def test_defaults_are_valid():
    validate(cfg())


@pytest.mark.parametrize(
    ("kw", "pattern"),
    [
        (
            {"policy": "nope"},
            r"unknown policy 'nope'; valid policies: expert, idm, constant_velocity",
        ),
        ({"suite": "nope"}, r"unknown suite 'nope'; valid suites: .*bench220"),
        ({"families": ["cruise", "nope"]}, r"unknown family 'nope'; valid families: .*cut_in"),
        ({"families": []}, r"families=\[\] selects nothing"),
        ({"seed": -1}, r"seed must be >= 0, got -1"),
        ({"limit": 0}, r"limit must be >= 1"),
        ({"workers": -2}, r"workers must be >= 0"),
        ({"episodes": 0}, r"episodes must be >= 1"),
        ({"policy": "checkpoint"}, r"policy=checkpoint needs checkpoint=PATH"),
        ({"policy": "idm", "checkpoint": "x.pt"}, r"only applies to policy=checkpoint"),
        ({"seed": 3}, r"seed=3 only applies to suite=train_mix; suite='quick' is a fixed list"),
        ({"suite": "bench220", "episodes": 10}, r"episodes=10 only applies to suite=train_mix"),
    ],
)
def test_validate_names_bad_value_and_valid_ones(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate(cfg(**kw))


def test_select_specs_filters_and_limits():
    from caps_rl.eval.report import select_specs

    specs = select_specs("bench220", families=["cut_in", "cruise"], limit=25)
    assert len(specs) == 25
    assert [s.family for s in specs[:20]] == ["cruise"] * 20 and specs[20].family == "cut_in"
    mix = select_specs("train_mix", seed=1, episodes=30)
    assert len(mix) == 30 and mix == select_specs("train_mix", seed=1, episodes=30)
    validate(cfg(suite="train_mix", seed=1, episodes=30))


def test_output_must_be_a_file(tmp_path):
    with pytest.raises(ValueError, match="must be a file path"):
        validate(cfg(output=str(tmp_path)))


def test_schema_rejects_unknown_keys_and_bad_types():
    c = cfg()
    with pytest.raises(Exception, match="foo"):
        c.foo = 1
    with pytest.raises(Exception, match="workers"):
        c.workers = "abc"


def test_unknown_override_keys():
    assert unknown_override_keys(
        [
            "policy=idm",
            "families=[cruise]",
            "hydra.run.dir=.",
            "foo=1",
            "+bar=2",
            "-cn",
            "evaluate",
            "--help",
            "limit",
        ]
    ) == ["foo", "bar"]


def _result():
    rows = [
        {**m.error_row("cruise", 0, "expert", "boom")},
    ]
    return m.aggregate(rows)


def test_table_lists_families_and_overall():
    text = format_table(_result(), "title")
    lines = text.splitlines()
    assert lines[0] == "title"
    assert (
        "DS" in lines[1] and "SR%" in lines[1] and "minTTC[s]" in lines[1] and "comf%" in lines[1]
    )
    assert any(line.startswith("cruise") for line in lines)
    assert lines[-1].startswith("overall")


def test_json_atomic_write_strict_and_no_half_file(tmp_path):
    path = tmp_path / "sub" / "r.json"
    write_json_atomic(str(path), {"a": math.nan, "b": [1.0, math.inf], "c": {"d": 2}})
    assert json.loads(path.read_text()) == {"a": None, "b": [1.0, None], "c": {"d": 2}}
    # a payload that cannot be serialised leaves the old file untouched and no temp file behind
    with pytest.raises(TypeError):
        write_json_atomic(str(path), {"x": object()})
    assert json.loads(path.read_text())["c"] == {"d": 2}
    assert sorted(os.listdir(path.parent)) == ["r.json"]
