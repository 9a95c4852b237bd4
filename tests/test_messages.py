"""The message schema: validation rules, JSON Schemas, round trips."""

from __future__ import annotations

import json

import jsonschema
import pytest

from service.messages import (
    Control,
    GroundTruth,
    MessageError,
    Observations,
    RunConfig,
    TrueMap,
    Unicycle,
    parse,
)

GOOD_CONTROL = {"stamp_ns": 25_000_000, "seq": 0, "u": [3.0, 0.1]}


@pytest.mark.parametrize(
    "payload, reason, fragment",
    [
        (b'{"stamp_ns": 1, "seq": 0, "u": [NaN, 1.0]}', "non_finite", "Control.u.0"),
        (b'{"stamp_ns": 1, "seq": 0, "u": [Infinity, 1.0]}', "non_finite", "finite"),
        (b'{"stamp_ns": 1, "seq": 0, "u": [1.0, 1.0], "speed": 2}', "unknown_field", "Control.speed"),
        (b'{"stamp_ns": 1, "seq": 0}', "missing_field", "Control.u"),
        (b'{"stamp_ns": 1, "seq": 0, "u": []}', "shape", "at least 1"),
        (b'{"stamp_ns": -5, "seq": 0, "u": [1.0]}', "schema", "greater than or equal to 0"),
        (b"{not json", "malformed_json", "Invalid JSON"),
        (b"\xff\xfe", "malformed_json", "Control"),
    ],
)
def test_control_rejections(payload, reason, fragment):
    with pytest.raises(MessageError) as ei:
        Control.from_json(payload)
    assert ei.value.reason == reason
    assert fragment in str(ei.value)


def test_negative_range_and_bad_bearing_rejected():
    bad = {"stamp_ns": 1, "seq": 0, "observations": [{"range_m": -0.5, "bearing_rad": 0.1}]}
    with pytest.raises(MessageError, match=r"observations\.0\.range_m"):
        Observations.from_json(json.dumps(bad))
    bad["observations"][0] = {"range_m": 1.0, "bearing_rad": 99.0}
    with pytest.raises(MessageError, match="bearing_rad"):
        Observations.from_json(json.dumps(bad))


def test_control_shape_against_config():
    c = Control(**GOOD_CONTROL)
    c.check_against(RunConfig())
    with pytest.raises(MessageError, match="expected 3 values") as ei:
        c.check_against(RunConfig(motion_model={"name": "odometry"}, control_noise=[0.1, 0.1, 0.01]))
    assert ei.value.reason == "shape"


def test_run_config_noise_must_fit_model():
    with pytest.raises(MessageError, match="control_noise: expected 2 values"):
        RunConfig.from_json(b'{"control_noise": [0.1, 0.1, 0.1]}')
    cfg = RunConfig(motion_model=Unicycle(), control_noise=[0.1, 0.05], robot_id="r1")
    assert parse(RunConfig, cfg.to_json()) == cfg
    with pytest.raises(MessageError, match="robot_id"):
        RunConfig.from_json(b'{"robot_id": "bad/id"}')


def test_messages_frozen():
    c = Control(**GOOD_CONTROL)
    with pytest.raises(Exception):
        c.seq = 3  # type: ignore[misc]


@pytest.mark.parametrize("model", [RunConfig, Control, Observations, GroundTruth, TrueMap])
def test_json_schema_is_valid_and_accepts_examples(model):
    schema = model.json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    examples = {
        RunConfig: json.loads(RunConfig().to_json()),
        Control: GOOD_CONTROL,
        Observations: {"stamp_ns": 1, "seq": 2, "observations": [{"range_m": 3.0, "bearing_rad": -0.2, "landmark_id": 4}]},
        GroundTruth: {"stamp_ns": 1, "seq": 0, "x": 1.0, "y": 2.0, "theta": None, "observed_landmark_ids": [3]},
        TrueMap: {"stamp_ns": 0, "landmarks": [{"id": 0, "x": 1.0, "y": 2.0}]},
    }
    jsonschema.validate(examples[model], schema)
    assert model.from_json(json.dumps(examples[model])).model_dump(mode="json") == examples[model] or model is RunConfig
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**examples[model], "unexpected": 1}, schema)
