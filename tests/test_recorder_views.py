"""The writer's map views (service/recorder_views.py) with their per-robot caches give the bytes the uncached
views give, whatever the maps do between calls (landmarks moved, added, dropped, reordered; the path grown,
its older part rewritten, -0.0 for 0.0), for robots interleaved and caches small enough to evict; and the
caches format only what changed."""

from __future__ import annotations

import numpy as np
import pytest

from service.messages import LandmarkEstimate, MapEstimate
from service.recorder_views import LandmarkCache, PathCache, map_views


def _map(robot: str, stamp: int, lms: dict[int, tuple[float, float, list[float]]]) -> bytes:
    return MapEstimate(robot_id=robot, stamp_ns=stamp, update_index=1, x=0.0, y=0.0, theta=0.0,
                       covariance=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], n_eff=10.0, particles=10,
                       landmarks=[LandmarkEstimate(id=i, x=x, y=y, covariance=c) for i, (x, y, c) in lms.items()]
                       ).to_json()


def _maps(seed: int, robot: str, n: int):
    rng = np.random.default_rng(seed)
    lms: dict[int, tuple[float, float, list[float]]] = {}
    path = np.empty((0, 3))
    for k in range(n):
        for i in rng.choice(40, int(rng.integers(0, 6)), replace=False).tolist():  # observed: moved or new
            a = rng.normal(0, 1, (2, 2))
            c = a @ a.T
            lms[i] = (float(rng.normal(0, 30)), float(rng.normal(0, 30)), [c[0, 0], c[0, 1], c[1, 0], c[1, 1]])
        if lms and rng.random() < 0.2:
            lms.pop(next(iter(lms)))  # dropped
        if k % 4 == 3:
            lms = dict(reversed(list(lms.items())))  # reordered
        path = np.vstack([path, rng.normal(0, 10, (int(rng.integers(0, 4)), 3))])
        if len(path) and rng.random() < 0.3:
            j = int(rng.integers(len(path)))
            path = path.copy()
            path[j:] += rng.normal(0, 1e-3, path[j:].shape)  # an older part rewritten (another ancestor)
        if len(path) and rng.random() < 0.2:
            path = path.copy()
            path[0, 2] = -0.0 if path[0, 2] == 0.0 else 0.0  # the same value, another bit pattern
        yield 1_000_000 + 500_000_000 * k, _map(robot, k, lms), (path.tobytes() if k % 5 else None)


@pytest.mark.parametrize("bounds", [(200_000, 100_000), (12, 10)])
def test_cached_views_are_the_uncached_bytes(bounds: tuple[int, int]) -> None:
    paths, landmarks = PathCache(bounds[0]), LandmarkCache(bounds[1])
    streams = [_maps(1, "r1", 40), _maps(2, "r2", 40)]
    total_poses = total_lms = 0
    for items in zip(*streams):
        for stamp, data, path in items:
            ref = map_views(stamp, data, path, paths=None, landmarks=None)
            assert map_views(stamp, data, path, paths=paths, landmarks=landmarks) == ref
            total_poses += 0 if path is None else len(path) // 24
            total_lms += len(MapEstimate.from_json(data).landmarks)
    if bounds[0] > 1000:  # nothing evicted: most poses and landmarks were taken from the caches
        assert paths.formatted < total_poses / 2 and landmarks.formatted < total_lms / 2


def test_an_unchanged_map_formats_nothing_again() -> None:
    paths, landmarks = PathCache(), LandmarkCache()
    stamp, data, _ = list(_maps(3, "r", 6))[-1]
    path = np.random.default_rng(0).normal(0, 5, (300, 3)).tobytes()
    first = map_views(stamp, data, path, paths, landmarks)
    n_p, n_l = paths.formatted, landmarks.formatted
    assert n_p == 300 and n_l == len(MapEstimate.from_json(data).landmarks) > 0
    assert map_views(stamp + 1, data, path, paths, landmarks)[1][1] != first[1][1]  # the stamp changed
    assert (paths.formatted, landmarks.formatted) == (n_p, n_l)
    longer = np.vstack([np.frombuffer(path).reshape(-1, 3), [[1.0, 2.0, 3.0]]]).tobytes()
    map_views(stamp, data, longer, paths, landmarks)
    assert paths.formatted == n_p + 1


def test_a_map_that_fails_leaves_the_caches_usable() -> None:
    paths, landmarks = PathCache(), LandmarkCache()
    stamp, data, path = list(_maps(4, "r", 11))[-1]
    bad = np.array([[0.0, 1.0, np.nan]]).tobytes()
    with pytest.raises(ValueError):
        map_views(stamp, data, bad, paths, landmarks)
    assert map_views(stamp, data, path, paths, landmarks) == map_views(stamp, data, path, None, None)


def test_landmark_rows_are_foxglove_s_bits_and_refuse_what_it_refuses() -> None:
    from service import foxglove
    from service.recorder_views import landmark_rows

    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 40):
        means = rng.normal(0, 30, (n, 2))
        a = rng.normal(0, 1, (n, 2, 2))
        covs = a @ np.swapaxes(a, 1, 2)
        covs[0] = [[1e-9, 0.0], [0.0, -1e-9]] if n > 1 else covs[0]  # slightly non-PD: a degenerate ellipse
        covs[-1, 0, 1] += 0.3  # not symmetric: both symmetrise
        ref = foxglove.landmark_rows(means, covs)
        got = landmark_rows(means, covs)
        assert got.shape == ref.shape and got.tobytes() == ref.tobytes()
        for k in range(n):  # a landmark's row does not depend on the others computed with it
            assert landmark_rows(means[k:k + 1], covs[k:k + 1]).tobytes() == ref[k:k + 1].tobytes()
    with pytest.raises(ValueError):
        landmark_rows(np.array([[0.0, np.inf]]), np.eye(2)[None])
    with pytest.raises(ValueError):
        foxglove.landmark_rows(np.array([[0.0, np.inf]]), np.eye(2)[None])


def test_float_texts_are_repr_s_texts_on_the_edges() -> None:
    from service.recorder_views import float_texts

    edges = [0.0, -0.0, 1e-4, -1e-4, 9.999999999999999e-05, 1e-5, 1.5e-7, 5e-324, 10.00001, 0.00010000001, 1e15,
             9999999999999998.0, 1e16, -1.2345678901234567e19, 1.7976931348623157e308, 0.1 + 0.2, 1 / 3, 2.5, 100.0]
    rng = np.random.default_rng(3)
    values = np.concatenate([edges, rng.normal(0, 50, 500), rng.normal(0, 1e-4, 200),
                             10.0 ** rng.uniform(-8, 20, 300) * rng.choice([-1, 1], 300)])
    assert float_texts(values) == [repr(v) for v in values.tolist()]
    even = values[:len(values) // 2 * 2]
    assert float_texts(even.reshape(-1, 2)) == [repr(v) for v in even.tolist()]  # any shape, row-major
    assert float_texts(np.array([3.0, 4.5])) == ["3.0", "4.5"] and float_texts(np.empty(0)) == []
