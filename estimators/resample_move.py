"""SOFastSLAM with fixed-lag resample-move steps (Gilks & Berzuini 2001): an opt-in remedy for path degeneracy.

docs/pareto.md derives it and gives its conditions and the measured comparison. After every epoch at which
the filter resampled, each particle's last ``lag`` epochs are redrawn by a Metropolis-Hastings step whose
proposal is the filter's own: from the particle's state ``lag`` epochs ago (pose and map), SOFastSLAM's
DD2 proposal (eqs. 9-27) and landmark updates (eqs. 28-37) are run again over the same controls and
observations (a fixed-lag block proposal, Doucet, Briers & Senecal 2006, used as an independence MH
kernel). With ``q`` that block proposal and ``pi`` the filter's target over the block,
``pi(x) / q(x) = prod_e w_e(x)``, the product of the filter's incremental weights over the block (eq. 27),
so the block ``x'`` is accepted with probability

    alpha = min(1, prod_e w_e(x') / prod_e w_e(x))                                 (docs/pareto.md, eq. R1)

which leaves the particle's target invariant (exact when eq. 27 is the exact predictive likelihood,
the linear-Gaussian case; the same approximation the filter's weights make). Duplicates made by
resampling then leave the resampling epoch with different recent paths and maps, and the path history
(``ParticleSet.hist_*``) is rewritten over the lag so that each particle's stored path is its own.

``options={"mode": "block"}`` runs the same replay at *every* epoch as fixed-lag block sampling (Doucet,
Briers & Senecal 2006) instead: every particle takes the new block, weighted by

    w_t = w_{t-1} * prod_{e=t-L+1..t} w_e(x') / prod_{e=t-L+1..t-1} w_e(x)          (docs/pareto.md, eq. R2)

(the old block's proposal as the backward kernel), and resampling follows with the filter's rule.

Registered as the estimator ``sofastslam-rm``; ``options={"lag": L}`` (epochs, default 4, at least 1) and
``"mode"`` (``"move"``, default, or ``"block"``).
Vectorised over particles (the compiled SOFastSLAM kernels run over all M particles of the block at
once); every random number comes from the injected Generator (the block's normals, resampling-free
replays, and one uniform per particle for the acceptance).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import particles as pc
from .base import FilterConfig
from .particle_paths import history_rewritten
from .sofastslam import SOFastSLAM

__all__ = ["SOFastSLAMResampleMove", "DEFAULT_LAG", "MODES", "distinct_at_lag"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Default lag (epochs) of the move.
DEFAULT_LAG = 4
#: ``options["mode"]``: ``"move"`` (resample-move, eq. R1, default) or ``"block"`` (block sampling, eq. R2).
MODES: tuple[str, ...] = ("move", "block")

_LM_FIELDS = ("lm_mean", "lm_sqrt", "lm_count", "lm_misses", "lm_ids")


@dataclass
class _Epoch:
    """One epoch of the window: the controls before it, its observations, and per particle its state after the
    epoch (rows = the current particles) and its log incremental weight (eq. 27)."""

    controls: list[tuple[Array, float]]
    z: Array
    ids: NDArray[np.int64] | None
    state: dict[str, np.ndarray] = field(default_factory=dict)
    loglik: Array = field(default_factory=lambda: np.zeros(0))


def _snapshot(ps: pc.ParticleSet) -> dict[str, np.ndarray]:
    """Copies of the particle arrays a replay starts from (only the used landmark slots)."""
    n = max(ps.max_landmarks, 1)
    out = {k: getattr(ps, k)[:, :n].copy() for k in _LM_FIELDS}
    out["poses"] = ps.poses.copy()
    out["n_lm"] = ps.n_lm.copy()
    out["pose_sqrt"] = ps.extra["pose_sqrt"].copy()
    return out


def _gather(state: dict[str, np.ndarray], idx: NDArray[np.int64]) -> dict[str, np.ndarray]:
    return {k: v[idx] for k, v in state.items()}


def _particles_from(state: dict[str, np.ndarray], history_max: int) -> pc.ParticleSet:
    """A particle set holding ``state`` (equal weights, an empty history)."""
    m = state["poses"].shape[0]
    n = state["lm_mean"].shape[1]
    ps = pc.make_particles(m, np.zeros(3), capacity=max(2 * n, 16), extra={"pose_sqrt": state["pose_sqrt"].copy()},
                           history_capacity=16, history_max=history_max)  # fmt: skip
    ps.poses[:] = state["poses"]
    ps.n_lm[:] = state["n_lm"]
    for k in _LM_FIELDS:
        getattr(ps, k)[:, :n] = state[k]
    return ps


def _widen(a: np.ndarray, n: int, fill: int) -> np.ndarray:
    """``a`` with its landmark axis (1) padded to ``n`` slots with ``fill``."""
    if a.ndim < 2 or a.shape[1] >= n:
        return a
    pad = np.full((a.shape[0], n - a.shape[1], *a.shape[2:]), fill, dtype=a.dtype)
    return np.concatenate([a, pad], axis=1)


def _assign_rows(dst: dict[str, np.ndarray], src: dict[str, np.ndarray], rows: NDArray[np.int64]) -> dict[str, np.ndarray]:
    """A copy of ``dst`` whose ``rows`` are ``src``'s (both widened to the larger landmark count)."""
    n = max(dst["lm_mean"].shape[1], src["lm_mean"].shape[1])
    out: dict[str, np.ndarray] = {}
    for k, a in dst.items():
        fill = -1 if k == "lm_ids" else 0
        a = _widen(a, n, fill).copy() if k in _LM_FIELDS else a.copy()
        b = _widen(src[k], n, fill) if k in _LM_FIELDS else src[k]
        a[rows] = b[rows]
        out[k] = a
    return out


def _write_rows(ps: pc.ParticleSet, state: dict[str, np.ndarray], rows: NDArray[np.int64]) -> None:
    """``ps``'s particles ``rows`` take the values of ``state``'s ``rows`` (landmark capacity grown if needed)."""
    n = state["lm_mean"].shape[1]
    pc.ensure_capacity(ps, n)
    ps.poses[rows] = state["poses"][rows]
    ps.n_lm[rows] = state["n_lm"][rows]
    ps.extra["pose_sqrt"][rows] = state["pose_sqrt"][rows]
    for k in _LM_FIELDS:
        a = getattr(ps, k)
        a[rows, :n] = state[k][rows]
        a[rows, n:] = -1 if k == "lm_ids" else 0


class _Replayer(SOFastSLAM):
    """SOFastSLAM that never resamples and records each epoch's raw log incremental weight (eq. 27)."""

    name = "sofastslam-rm-replay"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        super().__init__(config.with_(resample_threshold=0.0), rng)
        self.loglik = np.zeros(config.particles)

    def _finish(self, ps: pc.ParticleSet, kind: Any, slot: Any, nis: Array, best: int) -> None:
        self.loglik = ps.log_weights.copy()  # weights were zero before the epoch: the raw increments
        super()._finish(ps, kind, slot, nis, best)


class SOFastSLAMResampleMove(SOFastSLAM):
    """SOFastSLAM + fixed-lag resample-move (module docstring); ``options={"lag": L}``."""

    name = "sofastslam-rm"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        lag = config.options.get("lag", DEFAULT_LAG)
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 1:
            raise ValueError(f"option 'lag': expected an integer number of epochs >= 1, got {lag!r}")
        self.lag = int(lag)
        self.mode = str(config.options.get("mode", "move"))
        if self.mode not in MODES:
            raise ValueError(f"option 'mode': expected one of {list(MODES)}, got {self.mode!r}")
        self._threshold = float(config.resample_threshold)
        # block mode resamples itself, after the block proposal's weights (the standard step never resamples)
        super().__init__(config.with_(resample_threshold=0.0) if self.mode == "block" else config, rng)
        self.__dict__["_replayer"] = _Replayer(config, rng)
        self._reset_window()

    def _reset_window(self) -> None:
        d = self.__dict__
        d["_window"] = deque(maxlen=self.lag)
        d["_base"] = _snapshot(self.ps)  # the state `lag` epochs ago (rows = current particles); first the prior
        d["_controls"] = []
        d["_lw0"] = None
        d["_raw"] = np.zeros(0)
        d["_moves"] = {"moves": 0, "proposed": 0, "accepted": 0}

    # -- bookkeeping around the filter's own steps ----------------------------------------------------

    def predict(self, control: Array, dt: float) -> None:
        self.__dict__["_controls"].append((np.array(control, dtype=np.float64, copy=True), float(dt)))
        super().predict(control, dt)

    def predict_many(self, controls: Array, dts: Array, out: Array) -> None:
        ctl = self.__dict__["_controls"]
        ctl.extend((np.array(c, dtype=np.float64, copy=True), float(t)) for c, t in zip(controls, dts))
        # each control through predict() of SOFastSLAM (the numbers of predict_many, no double recording)
        for k in range(len(dts)):
            SOFastSLAM.predict(self, controls[k], float(dts[k]))
            out[k] = self.mean_pose()

    def _finish(self, ps: pc.ParticleSet, kind: Any, slot: Any, nis: Array, best: int) -> None:
        lw0 = self.__dict__["_lw0"]
        self.__dict__["_raw"] = ps.log_weights - lw0 if lw0 is not None else np.zeros(ps.m)
        super()._finish(ps, kind, slot, nis, best)

    def reset(self, pose: Array | None = None) -> None:
        super().reset(pose)
        self._reset_window()

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """SOFastSLAM's update, then the bookkeeping of the window and, after a resampling, the move."""
        d = self.__dict__
        ps = self.ps
        d["_lw0"] = ps.log_weights.copy()
        d["_raw"] = np.zeros(ps.m)
        zc = np.array(z, dtype=np.float64, copy=True).reshape(-1, 2)
        idc = None if ids is None else np.array(ids, dtype=np.int64, copy=True)
        super().update(z, ids)
        ps = self.ps
        parent = ps.hist_parent[ps.n_hist - 1].copy()
        resampled = not np.array_equal(parent, np.arange(ps.m))
        win: deque[_Epoch] = d["_window"]
        if len(win) == self.lag:  # the oldest epoch leaves the window: its state is the new base
            d["_base"] = win[0].state
        if resampled:
            d["_base"] = _gather(d["_base"], parent)
            for ep in win:
                ep.state, ep.loglik = _gather(ep.state, parent), ep.loglik[parent]
        win.append(_Epoch(d["_controls"], zc, idc, _snapshot(ps), d["_raw"][parent] if resampled else d["_raw"]))
        d["_controls"] = []
        if self.mode == "block" and len(win) == self.lag:
            self._block()
        elif resampled and len(win) == self.lag:
            self._move()

    # -- the move (eq. R1) ------------------------------------------------------------------------

    def replay(self, rng: np.random.Generator | None = None) -> tuple[list[dict[str, np.ndarray]], list[Array]]:
        """The window run again from its base with ``rng`` (default the injected one): each epoch's state and raw
        log incremental weight (eq. 27), rows = the current particles. With the random numbers the filter drew
        over the window (no resampling in it) it gives the filter's own states and weights (tested)."""
        d = self.__dict__
        rep: _Replayer = d["_replayer"]
        rep.rng = self.rng if rng is None else rng
        rep.ps = _particles_from(d["_base"], 0)
        m = self.ps.m
        states: list[dict[str, np.ndarray]] = []
        lls: list[Array] = []
        for ep in d["_window"]:
            for c, dt in ep.controls:
                rep.predict(c, dt)
            rep.ps.log_weights[:] = 0.0
            rep.loglik = np.zeros(m)
            rep.update(ep.z, ep.ids)
            lls.append(rep.loglik)
            states.append(_snapshot(rep.ps))
        return states, lls

    def window_state(self) -> tuple[list[dict[str, np.ndarray]], list[Array]]:
        """The window as stored: each epoch's state and raw log incremental weight (rows = the current particles)."""
        win = self.__dict__["_window"]
        return [ep.state for ep in win], [ep.loglik for ep in win]

    def _move(self) -> None:
        d = self.__dict__
        win: deque[_Epoch] = d["_window"]
        ps = self.ps
        m = ps.m
        states, lls = self.replay()
        log_alpha = np.sum(lls, axis=0) - np.sum([ep.loglik for ep in win], axis=0)  # eq. R1
        u = self.rng.random(m)
        acc = np.flatnonzero(np.log(u) < np.minimum(log_alpha, 0.0))
        mv = d["_moves"]
        mv["moves"] += 1
        mv["proposed"] += m
        mv["accepted"] += int(acc.size)
        if acc.size == 0:
            return
        for ep, st, ll in zip(win, states, lls):
            ep.state = _assign_rows(ep.state, st, acc)
            ep.loglik = ep.loglik.copy()
            ep.loglik[acc] = ll[acc]
        _write_rows(ps, states[-1], acc)
        self._rewrite_history(ps, [ep.state["poses"] for ep in win])
        self.ps = ps  # the arrays were edited between an epoch and the next control: a new interval

    def _block(self) -> None:
        """Fixed-lag block sampling (Doucet, Briers & Senecal 2006; docs/pareto.md, eq. R2): every particle's last
        ``lag`` epochs redrawn from its state ``lag`` epochs ago, weighted by the new block's incremental weights
        over the old block's without its newest epoch; then resampling as SOFastSLAM does (eq. 38's rule)."""
        d = self.__dict__
        win: deque[_Epoch] = d["_window"]
        ps = self.ps
        m = ps.m
        states, lls = self.replay()
        old = np.sum([ep.loglik for ep in list(win)[:-1]], axis=0) if len(win) > 1 else np.zeros(m)
        lw = d["_lw0"] - old + np.sum(lls, axis=0)  # eq. R2
        for ep, st, ll in zip(win, states, lls):
            ep.state, ep.loglik = st, ll
        _write_rows(ps, states[-1], np.arange(m))
        ps.log_weights = lw
        pc.normalise(ps)
        mv = d["_moves"]
        mv["moves"] += 1
        mv["proposed"] += m
        mv["accepted"] += m
        if pc.maybe_resample(ps, self.rng, self._threshold, self.config.resampler):
            idx = ps.pending_parent.copy()
            ps.pending_parent = np.arange(m, dtype=np.int64)
            ps.hist_parent[ps.n_hist - 1] = idx
            history_rewritten(ps, ps.n_hist - 1)
            d["_base"] = _gather(d["_base"], idx)
            for ep in win:
                ep.state, ep.loglik = _gather(ep.state, idx), ep.loglik[idx]
        self._rewrite_history(ps, [ep.state["poses"] for ep in win])
        self.ps = ps

    def _rewrite_history(self, ps: pc.ParticleSet, poses: list[Array]) -> None:
        """Each particle's stored path over the window becomes its own (parents: itself, then its true ancestor)."""
        n, lag = ps.n_hist, len(poses)
        if n <= lag:
            return
        idx = np.arange(ps.m)
        for r in range(n - 1, n - lag - 1, -1):
            idx = ps.hist_parent[r, idx]
        ps.hist_parent[n - lag] = idx
        history_rewritten(ps, n - lag)
        for j, r in enumerate(range(n - lag, n)):
            ps.hist_poses[r] = poses[j]
            if j:
                ps.hist_parent[r] = np.arange(ps.m)

    def move_info(self) -> dict[str, Any]:
        """Moves made, particles proposed and accepted (an acceptance rate far from 0 says the move mixes)."""
        return dict(self.__dict__["_moves"], lag=self.lag)


def distinct_at_lag(ps: pc.ParticleSet, lag: int) -> tuple[int, int]:
    """``(distinct ancestor indices, distinct poses)`` of the current particles ``lag`` path rows back."""
    n = ps.n_hist
    if lag >= n:
        raise ValueError(f"lag {lag}: expected fewer than the {n} path rows stored")
    idx = np.arange(ps.m)
    for r in range(n - 1, n - 1 - lag, -1):
        idx = ps.hist_parent[r, idx]
    poses = ps.hist_poses[n - 1 - lag, idx]
    return int(np.unique(idx).size), int(np.unique(poses, axis=0).shape[0])
