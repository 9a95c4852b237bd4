"""The fast decoder of batch samples (service/messages_columnar.py) against the pydantic ``Batch`` model.

Property: for any payload (members mostly valid, with values at and beyond every bound, wrong
types, unknown and missing fields, hostile bytes), the fast decoder accepts exactly the samples
pydantic accepts, with exactly the same member values (a declined sample would take the slow
path: the session then validates with pydantic, which gives the reason); the columns hold those
values and each member's exact bytes.
"""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.messages import INT64_MAX, MAX_ABS_ANGLE_RAD, MAX_ABS_CONTROL, MAX_ABS_COORD_M, MAX_RANGE_M, MessageError, parse
from service.messages_batch import MAX_BATCH_MESSAGES, Batch, batch_payload
from service.messages_columnar import decode_batch, member_values

_BIG = [0, 1, -1, INT64_MAX, INT64_MAX + 1, -(2**63), 2**64, 1.0, 5.0, True, None, "7", 1e400]
_HOSTILE = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.sampled_from(_BIG + [MAX_ABS_CONTROL, -MAX_ABS_CONTROL, MAX_RANGE_M, MAX_ABS_COORD_M, MAX_ABS_ANGLE_RAD,
                            2 * math.pi, -2 * math.pi, math.nextafter(2 * math.pi, 10), -0.0, 5e-324, "1.0", [1.0]]),
    st.integers(min_value=-(2**65), max_value=2**65),
)


@st.composite
def _value(draw, valid: st.SearchStrategy) -> object:
    """Mostly a valid value of the field (so that many samples are accepted), sometimes a hostile one."""
    return draw(_HOSTILE) if draw(st.integers(0, 11)) == 0 else draw(valid)


def _float(lo: float, hi: float) -> st.SearchStrategy:
    return _value(st.one_of(st.floats(min_value=lo, max_value=hi), st.integers(min_value=int(lo), max_value=int(hi)),
                            st.sampled_from([lo, hi, 0.0, -0.0]).filter(lambda v: lo <= v <= hi)))


_INT = _value(st.one_of(st.integers(min_value=0, max_value=INT64_MAX), st.sampled_from([0, INT64_MAX])))
_U = _float(-MAX_ABS_CONTROL, MAX_ABS_CONTROL)
_COORD = _float(-MAX_ABS_COORD_M, MAX_ABS_COORD_M)
_HEADING = _float(-MAX_ABS_ANGLE_RAD, MAX_ABS_ANGLE_RAD)


def _maybe(d: dict, draw, extra: bool) -> dict:
    if extra and draw(st.integers(0, 19)) == 0:
        d = dict(d, odometry=1)
    if draw(st.integers(0, 19)) == 0 and d:
        d = dict(d)
        d.pop(draw(st.sampled_from(sorted(d))))
    return d


@st.composite
def _member(draw, kind: str) -> dict:
    if kind == "control":
        d = {"stamp_ns": draw(_INT), "seq": draw(_INT),
             "u": draw(st.lists(_U, min_size=0 if draw(st.integers(0, 15)) == 0 else 1, max_size=6 + (draw(st.integers(0, 15)) == 0)))}
    elif kind == "observations":
        obs = [{"range_m": draw(_float(0.0, MAX_RANGE_M)), "bearing_rad": draw(_float(-2 * math.pi, 2 * math.pi)),
                **({"landmark_id": draw(st.one_of(st.none(), _INT))} if draw(st.booleans()) else {})}
               for _ in range(draw(st.integers(0, 3)))]
        d = {"stamp_ns": draw(_INT), "seq": draw(_INT), "observations": obs}
    else:
        d = {"stamp_ns": draw(_INT), "seq": draw(_INT), "x": draw(_COORD), "y": draw(_COORD)}
        if draw(st.booleans()):
            d["theta"] = draw(st.one_of(st.none(), _HEADING))
        if draw(st.booleans()):
            d["observed_landmark_ids"] = draw(st.one_of(st.none(), st.lists(_INT, max_size=3)))
    return _maybe(d, draw, True)


@st.composite
def _payload(draw) -> bytes:
    d = {}
    for kind in ("control", "observations", "truth"):
        if draw(st.booleans()):
            d[kind] = draw(st.lists(_member(kind), max_size=4))
    d = _maybe(d, draw, True)
    return json.dumps(d).encode()  # 1e400 becomes the literal Infinity


def _pydantic(payload: bytes):
    try:
        return parse(Batch, payload)
    except MessageError:
        return None


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_payload())
def test_the_fast_decoder_accepts_only_what_pydantic_accepts_with_the_same_values(payload: bytes) -> None:
    fast = member_values(payload)
    slow = _pydantic(payload)
    cb = decode_batch(payload)
    if fast is None:
        assert cb is None
        assert slow is None, payload  # nor does the lane decline a sample pydantic accepts (it would take the slow path)
        return
    assert slow is not None, payload
    assert fast == slow.model_dump(), payload
    if cb is not None:  # columns: the same values, each member's bytes
        assert cb.c_stamps == [c.stamp_ns for c in slow.control] and cb.c_seqs == [c.seq for c in slow.control]
        if slow.control:
            np.testing.assert_array_equal(cb.c_u, np.array([c.u for c in slow.control]))
        for z, ids, e in zip(cb.o_z, cb.o_ids, slow.observations):
            np.testing.assert_array_equal(z, np.array([(o.range_m, o.bearing_rad) for o in e.observations]).reshape(-1, 2))
            assert ids.tolist() == [-1 if o.landmark_id is None else o.landmark_id for o in e.observations]
        assert cb.t_stamps == [t.stamp_ns for t in slow.truth]
        members = json.loads(payload)
        for raws, key in ((cb.c_raw, "control"), (cb.o_raw, "observations"), (cb.t_raw, "truth")):
            assert [json.loads(r) for r in raws] == members.get(key, [])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(min_value=-MAX_ABS_CONTROL, max_value=MAX_ABS_CONTROL, allow_nan=False), min_size=2, max_size=2),
       st.text(alphabet="0123456789", min_size=1, max_size=25), st.integers(-330, 330))
def test_float_literals_decode_to_the_same_double(u: list[float], digits: str, exp: int) -> None:
    lit = f"{digits[0]}.{digits[1:] or '0'}e{exp}"
    payload = b'{"control":[{"stamp_ns":1,"seq":2,"u":[%s,%s]}],"truth":[{"stamp_ns":1,"seq":0,"x":%s,"y":0}]}' % (
        repr(u[0]).encode(), lit.encode(), lit.encode())
    fast, slow = member_values(payload), _pydantic(payload)
    if fast is not None:
        assert slow is not None and fast == slow.model_dump()
    if slow is not None and abs(float(lit)) <= MAX_ABS_CONTROL:
        assert fast == slow.model_dump()  # the fast decoder does not decline a plain valid number


def test_hostile_samples_are_declined_and_rejected_by_pydantic() -> None:
    good = {"stamp_ns": 1, "seq": 2, "u": [1.0, 2.0]}
    hostile = [
        b"", b"\xff\xfe", b"[]", b"{}", b'{"control": [', b"null", b'{"control": {}}',
        json.dumps({"control": [good, dict(good, u=[1e400, 0])]}).encode().replace(b"Infinity", b"1e400"),
        b'{"control":[{"stamp_ns":1,"seq":2,"u":[NaN,1]}]}',
        json.dumps({"control": [dict(good, seq="7")]}).encode(),
        json.dumps({"control": [dict(good, seq=2.0)]}).encode(),
        json.dumps({"control": [dict(good, seq=True)]}).encode(),
        json.dumps({"control": [dict(good, u=[])]}).encode(),
        json.dumps({"control": [dict(good, u=[1.0] * 7)]}).encode(),
        json.dumps({"control": [good], "odometry": []}).encode(),
        json.dumps({"control": [dict(good, stamp_ns=INT64_MAX + 1)]}).encode(),
        json.dumps({"observations": [{"stamp_ns": 1, "seq": 1, "observations": [{"range_m": -1.0, "bearing_rad": 0}]}]}).encode(),
        json.dumps({"control": [good] * (MAX_BATCH_MESSAGES + 1)}).encode(),
    ]
    for p in hostile:
        assert decode_batch(p) is None, p
        assert _pydantic(p) is None, p


def test_a_batch_of_the_publisher_decodes_in_columns_with_the_members_bytes() -> None:
    from service.messages import Control, GroundTruth, Observation, Observations

    c = [Control(stamp_ns=10 * i, seq=i, u=[0.5 * i, -0.1]) for i in range(3)]
    o = [Observations(stamp_ns=20, seq=0, observations=[Observation(range_m=3.0, bearing_rad=0.1, landmark_id=4),
                                                        Observation(range_m=2.0, bearing_rad=-0.3)])]
    t = [GroundTruth(stamp_ns=20, seq=5, x=1.0, y=2.0)]
    members = [(m, m.to_json()) for m in (*c, *o, *t)]
    cb = decode_batch(batch_payload(members))
    assert cb is not None and cb.members() == 5
    assert cb.c_raw == [m.to_json() for m in c] and cb.o_raw == [o[0].to_json()] and cb.t_raw == [t[0].to_json()]
    np.testing.assert_array_equal(cb.c_u, [[0.0, -0.1], [0.5, -0.1], [1.0, -0.1]])
    np.testing.assert_array_equal(cb.o_z[0], [[3.0, 0.1], [2.0, -0.3]])
    assert cb.o_ids[0].tolist() == [4, -1] and cb.t_seqs == [5]


def test_a_repeated_key_takes_the_last_value_as_pydantic_does() -> None:
    p = b'{"control":[{"stamp_ns":1,"seq":2,"u":[1,2]}],"control":[{"stamp_ns":3,"seq":4,"u":[1,2],"seq":5}]}'
    cb = decode_batch(p)
    slow = parse(Batch, p)
    assert cb is not None and cb.c_stamps == [3] and cb.c_seqs == [5] == [c.seq for c in slow.control]
    assert parse(Batch, b'{"control":[%s]}' % cb.c_raw[0]).control == slow.control  # the recorded bytes replay the same
