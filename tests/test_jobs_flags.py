"""``serve --jobs process|ray``, ``--ray-address``, ``--ray-logs`` (clients/serve_jobs.py; docs/ray.md)."""

from __future__ import annotations

import argparse
import importlib.util
import re

import pytest

from clients.serve_jobs import add_jobs_arguments, jobs_backend_from_args
from service.jobs_backend import JobsBackend

HAVE_RAY = importlib.util.find_spec("ray") is not None


@pytest.fixture(autouse=True)
def _no_env(monkeypatch):
    for name in ("SOFASTSLAM_JOBS", "SOFASTSLAM_RAY_ADDRESS", "SOFASTSLAM_RAY_LOGS"):
        monkeypatch.delenv(name, raising=False)


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_jobs_arguments(p)
    return p.parse_args(list(argv))


def test_the_default_is_the_process_pool() -> None:
    assert jobs_backend_from_args(_parse()) == JobsBackend() == JobsBackend(kind="process", ray_address=None, ray_logs="object")


@pytest.mark.skipif(not HAVE_RAY, reason='needs the ray extra: pip install -e ".[ray]"')
def test_ray_flags_and_variables(monkeypatch) -> None:
    assert jobs_backend_from_args(_parse("--jobs", "ray")) == JobsBackend(kind="ray")
    got = jobs_backend_from_args(_parse("--jobs", "ray", "--ray-address", "10.0.0.5:6379", "--ray-logs", "shared"))
    assert got == JobsBackend(kind="ray", ray_address="10.0.0.5:6379", ray_logs="shared")
    monkeypatch.setenv("SOFASTSLAM_JOBS", "ray")
    monkeypatch.setenv("SOFASTSLAM_RAY_ADDRESS", "auto")
    assert jobs_backend_from_args(_parse()) == JobsBackend(kind="ray", ray_address="auto")
    assert jobs_backend_from_args(_parse("--jobs", "process")) == JobsBackend()  # the flag wins; the address unused


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--jobs", "dask"], "--jobs ($SOFASTSLAM_JOBS): expected one of process, ray, got 'dask'"),
        (["--jobs", "ray", "--ray-logs", "nfs"], "--ray-logs ($SOFASTSLAM_RAY_LOGS): expected one of object, shared"),
        (["--ray-address", "auto"], "expected --jobs ray as well"),
        (["--ray-logs", "shared"], "expected --jobs ray as well"),
    ],
)
def test_bad_values_name_the_flag_and_what_was_expected(argv, message) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        jobs_backend_from_args(_parse(*argv))


def test_ray_missing_names_the_extra(monkeypatch) -> None:
    import clients.serve_jobs as sj

    monkeypatch.setattr(sj.importlib.util, "find_spec", lambda name: None if name == "ray" else object())
    with pytest.raises(ValueError, match=r'--jobs ray needs the ray package.*pip install -e "\.\[ray\]"'):
        jobs_backend_from_args(_parse("--jobs", "ray"))


def test_the_backend_checks_its_own_values() -> None:
    with pytest.raises(ValueError, match="expected 'process' or 'ray'"):
        JobsBackend(kind="spark")
    with pytest.raises(ValueError, match="needs the ray jobs backend"):
        JobsBackend(ray_address="auto")
