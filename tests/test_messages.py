"""The message schema: validation rules, bounds, rejection reasons, JSON Schemas, round trips
(docs/messages.md)."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from service.messages import (
    INT64_MAX,
    MAX_ABS_ANGLE_RAD,
    MAX_ABS_CONTROL,
    MAX_ABS_COORD_M,
    MAX_PARTICLES,
    REASONS,
    ROBOT_ID_PATTERN,
    ROBOT_ID_RE,
    UINT64_MAX,
    Control,
    GroundTruth,
    InputLimits,
    MessageError,
    Observations,
    PoseEstimate,
    RunConfig,
    SessionStatus,
    TrueMap,
    Unicycle,
    is_robot_id,
    parse,
)

GOOD_CONTROL = {"stamp_ns": 25_000_000, "seq": 0, "u": [3.0, 0.1]}
GOOD_OBS = {"stamp_ns": 1, "seq": 2, "observations": [{"range_m": 3.0, "bearing_rad": -0.2, "landmark_id": 4}]}
GOOD_TRUTH = {"stamp_ns": 1, "seq": 0, "x": 1.0, "y": 2.0, "theta": None, "observed_landmark_ids": [3]}
GOOD_MAP = {"stamp_ns": 0, "landmarks": [{"id": 0, "x": 1.0, "y": 2.0}]}


def rejection(model, payload) -> MessageError:
    data = payload if isinstance(payload, (bytes, str)) else json.dumps(payload)
    with pytest.raises(MessageError) as ei:
        parse(model, data)
    return ei.value


@pytest.mark.parametrize(
    "payload, reason, fragment",
    [
        (b'{"stamp_ns": 1, "seq": 0, "u": [NaN, 1.0]}', "non_finite", "Control.u.0"),
        (b'{"stamp_ns": 1, "seq": 0, "u": [Infinity, 1.0]}', "non_finite", "finite"),
        (b'{"stamp_ns": 1, "seq": 0, "u": [1e400, 1.0]}', "non_finite", "Control.u.0"),
        (b'{"stamp_ns": 1, "seq": 0, "u": [1.0, 1.0], "speed": 2}', "unknown_field", "Control.speed"),
        (b'{"stamp_ns": 1, "seq": 0}', "missing_field", "Control.u"),
        (b'{"stamp_ns": 1, "seq": 0, "u": []}', "shape", "at least 1"),
        (b'{"stamp_ns": -5, "seq": 0, "u": [1.0]}', "out_of_range", "greater than or equal to 0"),
        (b'{"stamp_ns": 1, "seq": 0, "u": "ab"}', "wrong_type", "Control.u"),
        (b"{not json", "malformed_json", "Invalid JSON"),
        (b"\xff\xfe", "malformed_json", "Control"),
        (b"[1, 2]", "malformed_json", "expected a JSON object"),
        (b"null", "malformed_json", "expected a JSON object"),
        (b"", "malformed_json", "Control"),
    ],
)
def test_control_rejections(payload, reason, fragment):
    err = rejection(Control, payload)
    assert err.reason == reason
    assert fragment in str(err)


# --- the single values (issue 11, points 1, 2, 10) ------------------------------------


@pytest.mark.parametrize("stamp", [2**64, 2**63, INT64_MAX + 1, -1])
def test_stamps_beyond_int64_rejected_naming_the_bound(stamp):
    err = rejection(Control, {**GOOD_CONTROL, "stamp_ns": stamp})
    assert err.reason == "out_of_range"
    assert "Control.stamp_ns" in str(err)
    assert str(INT64_MAX) in str(err) or "greater than or equal to 0" in str(err)


def test_largest_stamp_seq_and_id_accepted():
    c = parse(Control, json.dumps({"stamp_ns": INT64_MAX, "seq": INT64_MAX, "u": [1, 2]}))
    assert (c.stamp_ns, c.seq) == (INT64_MAX, INT64_MAX)
    obs = {**GOOD_OBS, "observations": [{"range_m": 1.0, "bearing_rad": 0.0, "landmark_id": INT64_MAX}]}
    assert parse(Observations, json.dumps(obs)).observations[0].landmark_id == INT64_MAX
    assert rejection(Observations, {**obs, "observations": [{"range_m": 1, "bearing_rad": 0, "landmark_id": 2**63}]}).reason == "out_of_range"


@pytest.mark.parametrize("value", ["1000", True, False, 1000.0, 1.5, None, [1000], {"v": 1}])
@pytest.mark.parametrize("field", ["stamp_ns", "seq"])
def test_integers_are_strict(field, value):
    err = rejection(Control, {**GOOD_CONTROL, field: value})
    assert err.reason == "wrong_type", err
    assert f"Control.{field}" in str(err)


@pytest.mark.parametrize("value", ["3.0", True, None])
def test_floats_are_strict(value):
    err = rejection(Control, {**GOOD_CONTROL, "u": [value, 0.1]})
    assert err.reason == "wrong_type" and "Control.u.0" in str(err)


def test_json_integers_accepted_for_floats():
    c = parse(Control, b'{"stamp_ns": 1, "seq": 0, "u": [3, -1]}')
    assert c.u == [3.0, -1.0] and all(type(v) is float for v in c.u)
    cfg = parse(RunConfig, b'{"initial_pose": [1, 2, 0], "sensor": {"max_range_m": 80}}')
    assert cfg.initial_pose == (1.0, 2.0, 0.0) and cfg.sensor.max_range_m == 80.0


def test_booleans_are_strict():
    assert rejection(RunConfig, {"observations_have_ids": 1}).reason == "wrong_type"
    assert rejection(RunConfig, {"observations_have_ids": "true"}).reason == "wrong_type"
    assert parse(RunConfig, b'{"observations_have_ids": false}').observations_have_ids is False


def test_huge_control_and_range_rejected():
    err = rejection(Control, {**GOOD_CONTROL, "u": [1e300, 1.0]})
    assert err.reason == "out_of_range" and "Control.u.0" in str(err) and "1000000000" in str(err)
    bad = {**GOOD_OBS, "observations": [{"range_m": 1e300, "bearing_rad": 0.0}]}
    err = rejection(Observations, bad)
    assert err.reason == "out_of_range" and "observations.0.range_m" in str(err)
    assert parse(Control, json.dumps({**GOOD_CONTROL, "u": [MAX_ABS_CONTROL, -MAX_ABS_CONTROL]})).u[0] == MAX_ABS_CONTROL


def test_negative_range_and_bad_bearing_rejected():
    bad = {"stamp_ns": 1, "seq": 0, "observations": [{"range_m": -0.5, "bearing_rad": 0.1}]}
    err = rejection(Observations, bad)
    assert err.reason == "out_of_range" and "observations.0.range_m" in str(err)
    bad["observations"][0] = {"range_m": 1.0, "bearing_rad": 99.0}
    err = rejection(Observations, bad)
    assert err.reason == "out_of_range" and "bearing_rad" in str(err)


@pytest.mark.parametrize(
    "model, payload, where",
    [
        (GroundTruth, {**GOOD_TRUTH, "x": 1e300}, "GroundTruth.x"),
        (GroundTruth, {**GOOD_TRUTH, "y": -MAX_ABS_COORD_M * 1.01}, "GroundTruth.y"),
        (GroundTruth, {**GOOD_TRUTH, "theta": 1e300}, "GroundTruth.theta"),
        (GroundTruth, {**GOOD_TRUTH, "observed_landmark_ids": [2**63]}, "observed_landmark_ids.0"),
        (TrueMap, {"stamp_ns": 0, "landmarks": [{"id": 0, "x": 1e9, "y": 0.0}]}, "landmarks.0.x"),
        (TrueMap, {"stamp_ns": 0, "landmarks": [{"id": -1, "x": 0.0, "y": 0.0}]}, "landmarks.0.id"),
        (RunConfig, {"initial_pose": [1e300, 0.0, 0.0]}, "initial_pose.0"),
        (RunConfig, {"initial_pose": [0.0, 0.0, MAX_ABS_ANGLE_RAD * 2]}, "initial_pose.2"),
        (RunConfig, {"seed": -1}, "RunConfig.seed"),
        (RunConfig, {"seed": 2**64}, "RunConfig.seed"),
        (RunConfig, {"particles": 0}, "RunConfig.particles"),
        (RunConfig, {"particles": MAX_PARTICLES + 1}, "RunConfig.particles"),
        (RunConfig, {"start_stamp_ns": 2**63}, "RunConfig.start_stamp_ns"),
        (RunConfig, {"control_noise": [1e300, 0.1]}, "control_noise.0"),
        (RunConfig, {"sensor": {"sigma_range_m": 1e-300}}, "sensor.sigma_range_m"),
        (RunConfig, {"sensor": {"max_range_m": 1e300}}, "sensor.max_range_m"),
        (RunConfig, {"motion_model": {"name": "bicycle", "wheelbase_m": 1e-300}}, "wheelbase_m"),
        (RunConfig, {"motion_model": {"name": "acfr", "laser_forward_m": 1e300}}, "laser_forward_m"),
        (RunConfig, {"limits": {"max_abs_control": 0.0}}, "limits.max_abs_control"),
        (RunConfig, {"limits": {"max_range_m": 1e300}}, "limits.max_range_m"),
    ],
)
def test_every_number_has_a_bound(model, payload, where):
    err = rejection(model, payload)
    assert err.reason == "out_of_range", err
    assert where in str(err)


def test_seed_bounds_fit_the_rng():
    for seed in (0, UINT64_MAX):
        cfg = parse(RunConfig, json.dumps({"seed": seed}))
        assert cfg.seed == seed
        np.random.default_rng(cfg.seed)  # the session's RNG accepts every seed the schema lets through
    assert parse(RunConfig, b'{"seed": null}').seed is None
    assert rejection(RunConfig, {"seed": 1.0}).reason == "wrong_type"
    assert rejection(RunConfig, {"seed": "7"}).reason == "wrong_type"


def test_text_fields_bounded():
    assert rejection(RunConfig, {"source": "x" * 5000}).reason == "shape"
    assert rejection(RunConfig, {"software_version": "1" * 200}).reason == "shape"
    assert rejection(RunConfig, {"source": 5}).reason == "wrong_type"


# --- robot ids ------------------------------------------------------------------------------

BAD_IDS = ["abc\n", "\nabc", "a\nb", "", "a" * 65, "robotø", "é", "a/b", "*", "a b", "a.b", "**", "$*"]


@pytest.mark.parametrize("robot_id", BAD_IDS)
def test_bad_robot_ids_rejected(robot_id):
    assert not is_robot_id(robot_id)
    err = rejection(RunConfig, {"robot_id": robot_id})
    assert err.reason == "schema" and "RunConfig.robot_id" in str(err)
    with pytest.raises(ValueError):
        RunConfig(robot_id=robot_id)


@pytest.mark.parametrize("robot_id", ["a", "R_2-x", "a" * 64, "0"])
def test_good_robot_ids(robot_id):
    assert is_robot_id(robot_id) and ROBOT_ID_RE.fullmatch(robot_id)
    assert parse(RunConfig, json.dumps({"robot_id": robot_id})).robot_id == robot_id


def test_robot_id_pattern_has_no_anchors_and_is_the_one_in_the_schema():
    assert not ROBOT_ID_PATTERN.startswith("^") and not ROBOT_ID_PATTERN.endswith("$")
    assert RunConfig.json_schema()["properties"]["robot_id"]["pattern"] == f"^{ROBOT_ID_PATTERN}$"
    assert not is_robot_id(5) and not is_robot_id(None) and not is_robot_id(b"abc")
    assert ROBOT_ID_RE.match("abc\n") and not is_robot_id("abc\n")  # why fullmatch, not match


# --- limits and configs -------------------------------------------------------------------


def test_input_limits_default_and_checks():
    cfg = RunConfig()
    assert cfg.limits == InputLimits() and cfg.limits.max_abs_control == 1e3 and cfg.limits.max_range_m == 1e4
    old = json.loads(cfg.to_json())
    del old["limits"]  # a log written before limits existed
    assert parse(RunConfig, json.dumps(old)).limits == InputLimits()
    tight = RunConfig(limits=InputLimits(max_abs_control=5.0, max_range_m=50.0))
    assert parse(RunConfig, tight.to_json()) == tight
    Control(stamp_ns=1, seq=0, u=[5.0, -5.0]).check_limits(tight.limits)
    with pytest.raises(MessageError, match=r"Control\.u\.1.*max_abs_control") as ei:
        Control(stamp_ns=1, seq=0, u=[1.0, -5.5]).check_limits(tight.limits)
    assert ei.value.reason == "out_of_range"
    obs = parse(Observations, json.dumps({**GOOD_OBS, "observations": [{"range_m": 50.0, "bearing_rad": 0}, {"range_m": 51.0, "bearing_rad": 0}]}))
    with pytest.raises(MessageError, match=r"observations\.1\.range_m.*max_range_m") as ei:
        obs.check_limits(tight.limits)
    assert ei.value.reason == "out_of_range"
    obs.check_limits(InputLimits())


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


def test_session_status_fields():
    st = SessionStatus(robot_id="r", estimator="sofastslam", particles=10, seed=1, default_config=False,
                       state="tracking", started_unix_s=0.0)
    assert (st.diverged, st.config_errors, st.last_config_error, st.queue_bytes, st.truth_maps_received) == (0, 0, None, 0, 0)
    props = SessionStatus.json_schema()["properties"]
    assert "never a config" in props["received"]["description"]
    assert "file name" in props["recording"]["description"]
    pose = PoseEstimate(robot_id="r", stamp_ns=INT64_MAX, update_index=0, trigger="control", x=1e12, y=0.0, theta=0.0)
    assert parse(PoseEstimate, pose.to_json()) == pose  # outputs: finite, not bounded like inputs


@pytest.mark.parametrize("model", [RunConfig, Control, Observations, GroundTruth, TrueMap])
def test_json_schema_is_valid_and_accepts_examples(model):
    schema = model.json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    examples = {
        RunConfig: json.loads(RunConfig().to_json()),
        Control: GOOD_CONTROL,
        Observations: GOOD_OBS,
        GroundTruth: GOOD_TRUTH,
        TrueMap: GOOD_MAP,
    }
    jsonschema.validate(examples[model], schema)
    assert model.from_json(json.dumps(examples[model])).model_dump(mode="json") == examples[model] or model is RunConfig
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**examples[model], "unexpected": 1}, schema)


def test_json_schema_states_the_bounds():
    props = Control.json_schema()["properties"]
    assert props["stamp_ns"]["maximum"] == INT64_MAX and props["stamp_ns"]["minimum"] == 0
    assert props["u"]["items"]["maximum"] == MAX_ABS_CONTROL
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**GOOD_CONTROL, "stamp_ns": 2**63}, Control.json_schema())


def _numeric_nodes(node: object, where: str = "") -> list[tuple[str, dict]]:
    out: list[tuple[str, dict]] = []
    if isinstance(node, dict):
        if node.get("type") in ("integer", "number"):
            out.append((where, node))
        for k, v in node.items():
            out += _numeric_nodes(v, f"{where}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _numeric_nodes(v, f"{where}[{i}]")
    return out


@pytest.mark.parametrize("model", [RunConfig, Control, Observations, GroundTruth, TrueMap])
def test_every_number_in_the_json_schema_is_bounded(model):
    """A structural guard: a new numeric input field without a bound fails here."""
    nodes = _numeric_nodes(model.json_schema())
    assert nodes
    for where, node in nodes:
        assert "maximum" in node, where
        assert "minimum" in node or "exclusiveMinimum" in node, where


def test_python_construction_is_strict_too():
    with pytest.raises(ValueError, match="valid integer"):
        Control(stamp_ns=True, seq=0, u=[1.0])
    with pytest.raises(ValueError, match="valid integer"):
        Control(stamp_ns=np.int64(5), seq=0, u=[1.0])  # convert with int()
    with pytest.raises(ValueError, match="less than or equal"):
        Control(stamp_ns=2**63, seq=0, u=[1.0])
    assert Control(stamp_ns=5, seq=0, u=[np.float64(1.5), 2]).u == [1.5, 2.0]


def test_pathological_json_is_malformed_not_a_crash():
    assert rejection(Control, b"[" * 100_000 + b"]" * 100_000).reason == "malformed_json"
    assert rejection(Control, b'{"stamp_ns": 1' + b"0" * 5000 + b', "seq": 0, "u": [1]}').reason in REASONS
    assert rejection(Control, b'{"stamp_ns": 1, "seq": 0, "u": [1]} trailing').reason == "malformed_json"
