"""A session's checkpoint of its estimator: its arrays copied, restored exactly (docs/design.md, "Service internals").

The session's worker takes a checkpoint of a finite estimator state at most every
``checkpoint_period_s`` and restores it when the state goes non-finite
(:mod:`service.session_estimates`). :func:`take` and :func:`restore` replace ``copy.deepcopy`` of
the estimator there with the same result, cheaper (about 0.25 ms a checkpoint at M = 100 with
``deepcopy``, most of it Python dispatch per object, the Generator's pickled state and the
frozen config copied needlessly; docs/live-performance.md, "Cheaper checkpoints and map
publications"):

- every ``numpy.ndarray`` is copied (``ndarray.copy()``, what ``deepcopy`` does for an array);
- containers (dict, list, tuple) and objects with a ``__dict__`` or ``__slots__`` (the estimator,
  its :class:`~estimators.particles.ParticleSet`, the path cache, the equivariant interval) are
  rebuilt field by field, without calling their ``__init__``, and shared references stay shared
  (a memo by ``id``, as ``deepcopy``'s);
- immutable leaves (numbers, strings, bytes, None, numpy scalars) and frozen dataclasses (the
  :class:`~estimators.base.FilterConfig`, which no estimator mutates) are shared, not copied;
- a ``numpy.random.Generator`` is kept as its bit generator's class and state (a dict, no pickle)
  and rebuilt on restore with that state, so the restored estimator draws the same numbers;
- a :class:`~estimators.particles.ParticleSet`'s path history (``hist_poses``, ``hist_parent``: capacity
  rows, of which the first ``n_hist`` hold the history) is kept as those rows only and rebuilt on
  restore at its capacity with zeros below them. Rows from ``n_hist`` on are written before they are
  read (``particles.record_history`` appends row ``n_hist``; halving a bounded history, resample-move's
  and the smoother's rewrites, and every walk touch rows below ``n_hist`` only: estimators/particles.py,
  particle_paths.py), so the restored estimator continues as a full copy would; a checkpoint early in a
  session copies a few rows of the 256 allocated, and a long one half of the ``path_history_max``
  rows on average instead of all (docs/live-performance.md, "The map publication without its model");
- anything else falls back to ``copy.deepcopy``.

Hand-written (a type dispatch of about 60 lines) because ``copy.deepcopy`` is the general tool and
its per-object generality is the cost; no library copies an object graph of numpy arrays faster.
The restored estimator continues bit for bit as the live one and as a ``deepcopy`` would
(tests/test_session_checkpoint.py, every estimator).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np

from estimators.particles import ParticleSet

__all__ = ["Checkpoint", "take", "restore"]

_SHARED = (int, float, complex, str, bytes, bool, type(None), np.generic, range, type)


class _Rng:
    """A ``numpy.random.Generator`` in a checkpoint: its bit generator's class and state."""

    __slots__ = ("cls", "state")

    def __init__(self, rng: np.random.Generator) -> None:
        bg = rng.bit_generator
        self.cls = type(bg)
        self.state = bg.state  # a fresh dict of plain ints

    def generator(self) -> np.random.Generator:
        bg = self.cls()
        bg.state = self.state
        return np.random.Generator(bg)


class _Rows:
    """An array of which only the first ``rows`` are kept (the rest is zeros when rebuilt: see the module docstring)."""

    __slots__ = ("head", "shape")

    def __init__(self, a: np.ndarray, n: int) -> None:
        self.head = a[:n].copy()
        self.shape = a.shape

    def array(self) -> np.ndarray:
        out = np.zeros(self.shape, dtype=self.head.dtype)
        out[: self.head.shape[0]] = self.head
        return out


_HISTORY_FIELDS = ("hist_poses", "hist_parent")  # ParticleSet's arrays of which rows >= n_hist are never read


class Checkpoint:
    """The copied state of one estimator (:func:`take`); :meth:`restore` gives a new estimator each call."""

    __slots__ = ("_tree",)

    def __init__(self, tree: Any) -> None:
        self._tree = tree

    def restore(self) -> Any:
        """A new estimator in the checkpoint's state (the checkpoint is left as it was, to restore again)."""
        return _copy(self._tree, {}, restoring=True)


def take(est: Any) -> Checkpoint:
    """A checkpoint of ``est`` (never modified; nothing of the checkpoint aliases its mutable state)."""
    return Checkpoint(_copy(est, {}, restoring=False))


def restore(ck: Checkpoint) -> Any:
    """``ck.restore()``: a new estimator in the checkpoint's state."""
    return ck.restore()


def _frozen_dataclass(obj: Any) -> bool:
    params = getattr(type(obj), "__dataclass_params__", None)
    return params is not None and params.frozen and dataclasses.is_dataclass(obj)


# what _copy does with an object, decided once per type (_kind): the per-object isinstance chain was most of a take
_SHARE, _ARRAY, _DICT, _LIST, _TUPLE, _GENERATOR, _RNG, _ROWS, _PARTICLES, _FIELDS, _SLOTTED, _DEEPCOPY = range(12)
_KINDS: dict[type, int] = {}


def _kind(obj: Any) -> int:
    """What :func:`_copy` does with objects of ``type(obj)`` (every test below depends on the type only)."""
    cls = type(obj)
    if isinstance(obj, _SHARED) or _frozen_dataclass(obj):
        kind = _SHARE
    elif isinstance(obj, np.ndarray):
        kind = _ARRAY
    elif cls is dict:
        kind = _DICT
    elif cls is list:
        kind = _LIST
    elif cls is tuple:
        kind = _TUPLE
    elif isinstance(obj, np.random.Generator):
        kind = _GENERATOR
    elif cls is _Rng:
        kind = _RNG
    elif cls is _Rows:
        kind = _ROWS
    elif cls is ParticleSet:
        kind = _PARTICLES
    elif hasattr(obj, "__dict__") and not isinstance(obj, type) and _plain_object(obj):
        kind = _FIELDS
    elif _slot_names(cls) and not hasattr(obj, "__dict__") and _plain_object(obj):
        kind = _SLOTTED
    else:
        kind = _DEEPCOPY
    _KINDS[cls] = kind
    return kind


def _copy(obj: Any, memo: dict[int, Any], restoring: bool) -> Any:
    kind = _KINDS.get(type(obj))
    if kind is None:
        kind = _kind(obj)
    if kind == _SHARE:
        return obj
    key = id(obj)
    got = memo.get(key)
    if got is not None:
        return got
    if kind == _ARRAY:
        out: Any = obj.copy()
    elif kind == _DICT:
        out = {}
        memo[key] = out
        for k, v in obj.items():
            out[k] = _copy(v, memo, restoring)
        return out
    elif kind == _LIST:
        out = []
        memo[key] = out
        out.extend(_copy(v, memo, restoring) for v in obj)
        return out
    elif kind == _TUPLE:
        out = tuple(_copy(v, memo, restoring) for v in obj)
    elif kind == _GENERATOR:
        out = _Rng(obj)
    elif kind == _RNG:
        out = obj.generator() if restoring else obj
    elif kind == _ROWS:
        out = obj.array() if restoring else obj
    elif kind == _PARTICLES and not restoring:
        return _particle_set(obj, memo)
    elif kind == _FIELDS or kind == _PARTICLES:
        cls = type(obj)
        out = cls.__new__(cls)
        memo[key] = out
        state = out.__dict__
        for k, v in obj.__dict__.items():
            state[k] = _copy(v, memo, restoring)
        for name in _slot_names(cls):
            if hasattr(obj, name):
                object.__setattr__(out, name, _copy(getattr(obj, name), memo, restoring))
        return out
    elif kind == _SLOTTED:
        cls = type(obj)
        out = cls.__new__(cls)
        memo[key] = out
        for name in _slot_names(cls):
            if hasattr(obj, name):
                object.__setattr__(out, name, _copy(getattr(obj, name), memo, restoring))
        return out
    else:
        out = copy.deepcopy(obj, {})
    memo[key] = out
    return out


def _particle_set(ps: ParticleSet, memo: dict[int, Any]) -> ParticleSet:
    """The copy of a particle set in a checkpoint: its path history as its used rows (module docstring)."""
    out = ParticleSet.__new__(ParticleSet)
    memo[id(ps)] = out
    n = ps.n_hist
    state = out.__dict__
    for k, v in ps.__dict__.items():
        if (k in _HISTORY_FIELDS and type(v) is np.ndarray and v.ndim >= 1 and type(n) is int
                and 0 <= n <= v.shape[0] and id(v) not in memo):
            state[k] = memo[id(v)] = _Rows(v, n)
        else:
            state[k] = _copy(v, memo, False)
    return out


_SLOTS: dict[type, tuple[str, ...]] = {}


def _slot_names(cls: type) -> tuple[str, ...]:
    names = _SLOTS.get(cls)
    if names is None:
        found: list[str] = []
        for klass in cls.__mro__:
            slots = klass.__dict__.get("__slots__", ())
            for s in (slots,) if isinstance(slots, str) else slots:
                if s not in ("__dict__", "__weakref__") and s not in found:
                    found.append(s)
        names = _SLOTS[cls] = tuple(found)
    return names


def _plain_object(obj: Any) -> bool:
    """An object copied field by field: no custom copy protocol (``__deepcopy__``, ``__reduce__`` of its own,
    ``__setstate__``), defined in Python (not a C or numba type)."""
    cls = type(obj)
    if getattr(cls, "__deepcopy__", None) is not None or getattr(cls, "__setstate__", None) not in (
        None, getattr(object, "__setstate__", None)
    ):
        return False
    if cls.__reduce_ex__ is not object.__reduce_ex__ or cls.__reduce__ is not object.__reduce__:
        return False
    return cls.__module__ not in ("builtins",) and not cls.__module__.startswith(("numba", "numpy"))
