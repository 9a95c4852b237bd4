"""Property test of the message schema (docs/messages.md): for any payload, :func:`parse` returns a
model whose every number lies within its documented bound and equals what was sent (no coercion),
or raises :class:`MessageError` with a documented reason; never any other exception."""

from __future__ import annotations

import json
import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from service.messages import (
    INT64_MAX,
    MAX_ABS_ANGLE_RAD,
    MAX_ABS_CONTROL,
    MAX_ABS_COORD_M,
    MAX_NOISE_STD,
    MAX_PARTICLES,
    MAX_RANGE_M,
    MAX_VEHICLE_DIM_M,
    MIN_NOISE_STD,
    MIN_WHEELBASE_M,
    REASONS,
    UINT64_MAX,
    Control,
    GroundTruth,
    MessageError,
    Observation,
    Observations,
    RunConfig,
    TrueLandmark,
    TrueMap,
    parse,
)

GOOD_CONTROL = {"stamp_ns": 25_000_000, "seq": 0, "u": [3.0, 0.1]}
GOOD_OBS = {"stamp_ns": 1, "seq": 2, "observations": [{"range_m": 3.0, "bearing_rad": -0.2, "landmark_id": 4}]}
GOOD_TRUTH = {"stamp_ns": 1, "seq": 0, "x": 1.0, "y": 2.0, "theta": None, "observed_landmark_ids": [3]}
GOOD_MAP = {"stamp_ns": 0, "landmarks": [{"id": 0, "x": 1.0, "y": 2.0}]}
TWO_PI = 2 * math.pi
_IDS = (0, INT64_MAX, False)  # (lo, hi, lo open)
# The documented bound of every number in the input models, by field name: (lo, hi, lo_open).
BOUNDS: dict[str, tuple[float, float, bool]] = {
    "stamp_ns": _IDS, "seq": _IDS, "start_stamp_ns": _IDS, "landmark_id": _IDS, "id": _IDS,
    "observed_landmark_ids": _IDS, "seed": (0, UINT64_MAX, False), "particles": (1, MAX_PARTICLES, False),
    "x": (-MAX_ABS_COORD_M, MAX_ABS_COORD_M, False), "y": (-MAX_ABS_COORD_M, MAX_ABS_COORD_M, False),
    "theta": (-MAX_ABS_ANGLE_RAD, MAX_ABS_ANGLE_RAD, False), "u": (-MAX_ABS_CONTROL, MAX_ABS_CONTROL, False),
    "range_m": (0.0, MAX_RANGE_M, False), "bearing_rad": (-TWO_PI, TWO_PI, False),
    "control_noise": (0.0, MAX_NOISE_STD, False), "sigma_range_m": (MIN_NOISE_STD, MAX_NOISE_STD, False),
    "sigma_bearing_rad": (MIN_NOISE_STD, TWO_PI, False), "max_range_m": (0.0, MAX_RANGE_M, True),
    "fov_rad": (0.0, TWO_PI, True), "wheelbase_m": (MIN_WHEELBASE_M, MAX_VEHICLE_DIM_M, False),
    "encoder_offset_m": (0.0, MAX_VEHICLE_DIM_M, False),
    "laser_forward_m": (-MAX_VEHICLE_DIM_M, MAX_VEHICLE_DIM_M, False),
    "laser_lateral_m": (-MAX_VEHICLE_DIM_M, MAX_VEHICLE_DIM_M, False),
    "max_abs_control": (0.0, MAX_ABS_CONTROL, True),
}
INT_FIELDS = {"stamp_ns", "seq", "start_stamp_ns", "landmark_id", "id", "observed_landmark_ids", "seed", "particles"}
INITIAL_POSE = [BOUNDS["x"], BOUNDS["y"], BOUNDS["theta"]]


def _check_number(name: str, v: object, bound: tuple[float, float, bool]) -> None:
    lo, hi, lo_open = bound
    if name in INT_FIELDS:
        assert type(v) is int, (name, v)
    else:
        assert type(v) is float and math.isfinite(v), (name, v)
    assert (v > lo if lo_open else v >= lo) and v <= hi, (name, v, bound)


def check_within_bounds(obj: object, name: str = "") -> None:
    """Every number of an accepted input lies within its documented bound (a number without one fails)."""
    if isinstance(obj, BaseModel):
        for field, value in obj:
            check_within_bounds(value, field)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            if name == "initial_pose":
                _check_number("x", v, INITIAL_POSE[i])
            else:
                check_within_bounds(v, name)
    elif isinstance(obj, bool):
        assert name == "observations_have_ids", name
    elif isinstance(obj, (int, float)):
        assert name in BOUNDS, f"number field {name!r} has no documented bound"
        _check_number(name, obj, BOUNDS[name])
    else:
        assert obj is None or isinstance(obj, str), (name, obj)


def same_json(sent: object, kept: object) -> bool:
    """``kept`` (the model's JSON dump) is what was sent, without coercion (an int may become a float)."""
    if isinstance(sent, bool) or sent is None or isinstance(sent, str):
        return type(kept) is type(sent) and kept == sent
    if isinstance(sent, int):
        return (type(kept) is int and kept == sent) or (type(kept) is float and kept == float(sent))
    if isinstance(sent, float):
        return type(kept) is float and kept == sent
    if isinstance(sent, list):
        return isinstance(kept, list) and len(kept) == len(sent) and all(map(same_json, sent, kept))
    if isinstance(sent, dict):
        return isinstance(kept, dict) and all(k in kept and same_json(v, kept[k]) for k, v in sent.items())
    return False


FULL_CONFIG = json.loads(RunConfig(seed=7, motion_model={"name": "acfr"}, source="t").to_json())
EXAMPLES = {
    RunConfig: FULL_CONFIG, Control: GOOD_CONTROL, Observations: GOOD_OBS, GroundTruth: GOOD_TRUTH, TrueMap: GOOD_MAP,
    Observation: GOOD_OBS["observations"][0], TrueLandmark: GOOD_MAP["landmarks"][0],
}
FIELD_NAMES = sorted(set(BOUNDS) | {"u", "observations", "landmarks", "motion_model", "name", "sensor", "limits",
                                    "robot_id", "initial_pose", "estimator", "source", "observations_have_ids"})

_edge_ints = st.sampled_from([0, 1, -1, INT64_MAX, INT64_MAX + 1, UINT64_MAX, UINT64_MAX + 1, -(2**63), 10**30, 100_001])
_edge_floats = st.sampled_from([
    0.0, -0.0, 1e300, -1e300, 1e8, -1e8, 1.00000001e8, 1e9, -1e9, 1e9 + 1, TWO_PI, -TWO_PI, 7.0, 1e-300, 5e-324,
    1e4, -1e4, 1e6, 1e-3, 1e-9, 1e-10, math.nan, math.inf, -math.inf, 1e3, -1e3, 1000.0001])
_edge_text = st.sampled_from(["1000", "true", "abc\n", "a" * 65, "bicycle", "acfr", "odometry", "unicycle",
                              "fastslam2", "", "NaN", "a/b", "*", "é", "x" * 5000])
_scalars = st.one_of(st.none(), st.booleans(), st.integers(), _edge_ints, st.floats(), _edge_floats,
                     st.floats(-2e9, 2e9), st.text(max_size=8), _edge_text)
_values = st.recursive(
    _scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.one_of(st.sampled_from(FIELD_NAMES), st.text(max_size=4)), inner, max_size=4)),
    max_leaves=8,
)
_log_scaled = st.builds(lambda m, e: m * 10.0**e, st.floats(-1.5, 1.5), st.integers(-12, 12))
_numbers = st.one_of(_edge_ints, _edge_floats, _log_scaled, st.integers(-10, 2**16), st.integers(2**62, UINT64_MAX + 10))
_replacements = st.one_of(_numbers, _values)


def _paths(obj: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


def _bound_at(payload: dict, path: tuple) -> tuple[str, tuple[float, float, bool]] | None:
    """The documented bound of the number at ``path`` in ``payload`` (None if it holds no number)."""
    value: object = payload
    for p in path:
        value = value[p]  # type: ignore[index]
    names = [p for p in path if isinstance(p, str)]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not names:
        return None
    if names[-1] == "initial_pose":
        return ("x" if path[-1] < 2 else "theta"), INITIAL_POSE[path[-1]]
    return names[-1], BOUNDS[names[-1]]


def _edges(name: str, bound: tuple[float, float, bool]) -> tuple[list, list]:
    """Values just inside and just outside a documented bound, of the field's JSON type."""
    lo, hi, lo_open = bound
    if name in INT_FIELDS:
        return [lo + lo_open, hi, (lo + hi) // 2], [lo if lo_open else lo - 1, hi + 1, 2 * hi + 1]
    inside = [math.nextafter(lo, math.inf) if lo_open else lo, hi, (lo + hi) / 2]
    if float(hi).is_integer():
        inside.append(int(hi))  # a JSON integer is accepted for a float
    return inside, [lo if lo_open else math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf), 1.5 * hi + 1]


def _numeric_paths(payload: dict) -> list[tuple]:
    return [p for p in _paths(payload) if _bound_at(payload, p) is not None]


def _set(payload: dict, path: tuple, value: object) -> None:
    parent: object = payload
    for p in path[:-1]:
        parent = parent[p]  # type: ignore[index]
    parent[path[-1]] = value  # type: ignore[index]


@st.composite
def hostile_payloads(draw) -> tuple[type, bytes]:
    model = draw(st.sampled_from(sorted(EXAMPLES, key=lambda m: m.__name__)))
    kind = draw(st.sampled_from(["mutate"] * 6 + ["random", "bytes", "truncated"]))
    if kind == "bytes":
        return model, draw(st.binary(max_size=64))
    if kind == "random":
        payload = draw(st.dictionaries(st.sampled_from(FIELD_NAMES), _values, max_size=6))
    else:
        payload = json.loads(json.dumps(EXAMPLES[model]))
        paths = _paths(payload)
        for _ in range(draw(st.integers(1, 3))):
            path = draw(st.sampled_from(paths))
            parent = payload
            for p in path[:-1]:
                parent = parent[p]
            action = draw(st.sampled_from(["replace", "replace", "replace", "delete", "extra"]))
            if action == "delete" and isinstance(parent, dict):
                parent.pop(path[-1], None)
            elif action == "extra" and isinstance(parent, dict):
                parent[draw(st.sampled_from(FIELD_NAMES))] = draw(_values)
            else:
                try:
                    bound = _bound_at(payload, path)
                    if bound is not None and draw(st.booleans()):
                        inside, outside = _edges(*bound)
                        value = draw(st.sampled_from(inside + outside))
                    else:
                        value = draw(_replacements)
                    parent[path[-1]] = value
                except (IndexError, KeyError, TypeError):
                    pass  # an earlier mutation replaced the parent
            paths = _paths(payload)
            if not paths:
                break
    data = json.dumps(payload, allow_nan=True).encode()
    if kind == "truncated":
        data = data[: draw(st.integers(0, len(data)))]
    return model, data


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(hostile_payloads())
def test_parse_accepts_only_bounded_values_or_raises_a_documented_reason(case):
    model, data = case
    try:
        msg = parse(model, data)
    except MessageError as exc:
        assert exc.reason in REASONS, (exc.reason, str(exc))
        assert str(exc).startswith(model.__name__), str(exc)
        return
    check_within_bounds(msg)
    assert same_json(json.loads(data), msg.model_dump(mode="json")), data
    assert parse(model, msg.to_json()) == msg


@st.composite
def one_number_at_its_bound(draw) -> tuple[type, bytes, str, object, bool]:
    """A valid example with one number replaced by a value just inside or just outside its bound."""
    model = draw(st.sampled_from(sorted(EXAMPLES, key=lambda m: m.__name__)))
    payload = json.loads(json.dumps(EXAMPLES[model]))
    path = draw(st.sampled_from(_numeric_paths(payload)))
    inside, outside = _edges(*_bound_at(payload, path))
    ok = draw(st.booleans())
    value = draw(st.sampled_from(inside if ok else outside))
    _set(payload, path, value)
    return model, json.dumps(payload).encode(), ".".join(map(str, path)), value, ok


@settings(max_examples=600, deadline=None)
@given(one_number_at_its_bound())
def test_documented_bounds_are_the_exact_bounds(case):
    """Every number just inside its documented bound is accepted, just outside it is out_of_range."""
    model, data, where, value, inside = case
    if inside:
        msg = parse(model, data)
        check_within_bounds(msg)
        assert same_json(json.loads(data), msg.model_dump(mode="json"))
    else:
        try:
            parse(model, data)
        except MessageError as exc:
            assert exc.reason == "out_of_range", (where, value, str(exc))
            named = str(exc).split(":", 1)[0].split(".")  # e.g. RunConfig.motion_model.acfr.wheelbase_m
            assert named[0] == model.__name__ and named[-1] == where.split(".")[-1], (where, str(exc))
            assert all(p in named for p in where.split(".")), (where, str(exc))
        else:
            raise AssertionError(f"{model.__name__}.{where} = {value!r} accepted beyond its documented bound")
