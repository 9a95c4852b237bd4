"""Every registered estimator is accepted by the service's RunConfig and runs live exactly as offline
(docs/messages.md: RunConfig.estimator; docs/pareto.md: the opt-in ``sofastslam-rm``)."""

from __future__ import annotations

import typing

import pytest

from _live import KIND, assert_same_estimate, offline, scenario, stream
from estimators.base import estimator_names
from service.manager import SessionManager
from service.messages import EstimatorName
from service.options import SessionOptions

WAIT = 120.0  # allows a cold numba compile on a busy machine


def test_the_message_schema_lists_exactly_the_registered_estimators() -> None:
    assert sorted(typing.get_args(EstimatorName)) == sorted(estimator_names())


@pytest.mark.parametrize("name", ["sofastslam-rm"])
def test_live_session_equals_offline_run(tmp_path, name: str) -> None:
    cfg, seq = scenario("r1", estimator=name)
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05)) as m:
        s = m.configure(cfg)
        for msg in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(WAIT)
        st = s.status()
        assert st.controls_processed == seq.n_controls and not st.rejected and not st.dropped
        assert_same_estimate(s.estimate(), offline(cfg, seq))
