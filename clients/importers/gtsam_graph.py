"""GTSAM ``load2D`` text graphs to a sofastslam run (``odometry`` controls, observations with ids).

Lines (``shared/datasets/gtsam_format_fixtures/README.md``, ``victoria_park/README.md`` section 2):

- ``ODOMETRY i j dx dy dth c11 c12 c13 c22 c23 c33``: relative pose of j in i's frame; covariance
  upper triangle (GTSAM ``NoiseFormatCOV``);
- ``EDGE2 i j dx dy dth v0 v1 v2 v3 v4 v5`` (also ``EDGE_SE2``): the same, covariance in TORO order
  ``[v0 v1 v4; v1 v2 v5; v4 v5 v3]`` (GTSAM ``NoiseFormatGRAPH``);
- ``LANDMARK i l x y v1 v2 v3``: landmark ``l`` at (x, y) in pose i's frame, read as
  ``range = hypot(x, y)``, ``bearing = atan2(y, x)`` with GTSAM's sigmas ``sigma_bearing = sqrt(v1 / 10)``,
  ``sigma_range = sqrt(v1)``;
- ``BR i l bearing range sigma_bearing sigma_range``: a bearing-range observation of landmark ``l``;
- ``VERTEX2 id x y theta`` (also ``VERTEX_SE2``): an initial guess; only the first pose's is used
  (as the initial pose). ``#`` comments and blank lines are skipped. Any other tag is an error.

Odometry edges must form a chain (the poses in the order the edges link them); an edge that does
not continue the chain (a loop closure) cannot be a control and is skipped, as are observations
from poses off the chain. The file has no time: pose k of the chain gets stamp ``k * dt`` (1 s by
default); control k (edge k-1 -> k) and pose k's observations share that stamp (controls first).
The run has one control-noise std per component and one sensor sigma: the medians over the file
(a note says when lines differ or covariances have off-diagonal terms, which are dropped).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimators.sequence import Sequence
from service.mcaplog import sequence_fields
from service.messages import Odometry, RunConfig, SensorModel

from .common import DatasetFormatError, ImportResult

__all__ = ["import_gtsam_graph", "FIELDS"]

log = logging.getLogger(__name__)

#: tag -> (number of fields including the tag, what they are)
FIELDS: dict[str, tuple[int, str]] = {
    "VERTEX2": (5, "VERTEX2 id x y theta"),
    "VERTEX_SE2": (5, "VERTEX_SE2 id x y theta"),
    "EDGE2": (12, "EDGE2 i j dx dy dtheta v0 v1 v2 v3 v4 v5"),
    "EDGE_SE2": (12, "EDGE_SE2 i j dx dy dtheta v0 v1 v2 v3 v4 v5"),
    "ODOMETRY": (12, "ODOMETRY i j dx dy dtheta c11 c12 c13 c22 c23 c33"),
    "LANDMARK": (8, "LANDMARK i l x y v1 v2 v3"),
    "BR": (7, "BR i l bearing range sigma_bearing sigma_range"),
}
_TAGS = ", ".join(FIELDS)


@dataclass(frozen=True)
class _Edge:
    i: int
    j: int
    delta: tuple[float, float, float]
    cov: np.ndarray  # (3, 3)
    line: int


@dataclass(frozen=True)
class _Obs:
    pose: int
    landmark: int
    r: float
    b: float
    sr: float
    sb: float
    line: int


def _int(tok: str, path: Path, line: int, what: str) -> int:
    try:
        v = int(tok)
    except ValueError:
        raise DatasetFormatError(path, line, f"a non-negative integer {what}", repr(tok)) from None
    if v < 0:
        raise DatasetFormatError(path, line, f"a non-negative integer {what}", repr(tok))
    return v


def _floats(toks: list[str], path: Path, line: int, spec: str) -> list[float]:
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        raise DatasetFormatError(path, line, f"numbers in {spec!r}", repr(" ".join(toks)[:80])) from None
    if not all(math.isfinite(v) for v in vals):
        raise DatasetFormatError(path, line, f"finite numbers in {spec!r}", repr(" ".join(toks)[:80]))
    return vals


def _parse(path: Path) -> tuple[list[_Edge], list[_Obs], dict[int, tuple[float, float, float]], Counter[str], int]:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DatasetFormatError(path, None, f"a GTSAM load2D text file ({_TAGS})", "no such file") from None
    edges: list[_Edge] = []
    obs: list[_Obs] = []
    vertices: dict[int, tuple[float, float, float]] = {}
    counts: Counter[str] = Counter()
    crlf = 0
    lines = raw.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    for n, bline in enumerate(lines, start=1):
        if bline.endswith(b"\r"):
            crlf += 1
            bline = bline[:-1]
        try:
            s = bline.decode("ascii").strip()
        except UnicodeDecodeError:
            raise DatasetFormatError(path, n, "ASCII text", "non-ASCII bytes") from None
        if not s or s.startswith("#"):
            counts["comment/blank lines"] += 1
            continue
        toks = s.split()
        tag = toks[0]
        if tag not in FIELDS:
            raise DatasetFormatError(path, n, f"a line starting with one of {_TAGS}", repr(s[:80]))
        want, spec = FIELDS[tag]
        if len(toks) != want:
            raise DatasetFormatError(path, n, f"{want} fields: {spec}", f"{len(toks)} fields: {s[:80]!r}")
        counts[tag] += 1
        if tag in ("VERTEX2", "VERTEX_SE2"):
            vid = _int(toks[1], path, n, "vertex id")
            x, y, th = _floats(toks[2:], path, n, spec)
            vertices.setdefault(vid, (x, y, th))
        elif tag in ("EDGE2", "EDGE_SE2", "ODOMETRY"):
            i = _int(toks[1], path, n, "pose id i")
            j = _int(toks[2], path, n, "pose id j")
            v = _floats(toks[3:], path, n, spec)
            if tag == "ODOMETRY":
                c11, c12, c13, c22, c23, c33 = v[3:]
                cov = np.array([[c11, c12, c13], [c12, c22, c23], [c13, c23, c33]])
            else:
                v0, v1, v2, v3, v4, v5 = v[3:]
                cov = np.array([[v0, v1, v4], [v1, v2, v5], [v4, v5, v3]])
            if not np.all(np.diag(cov) > 0):
                raise DatasetFormatError(path, n, f"positive variances in {spec!r}", repr(s[:80]))
            edges.append(_Edge(i, j, (v[0], v[1], v[2]), cov, n))
        elif tag == "LANDMARK":
            i = _int(toks[1], path, n, "pose id i")
            lm = _int(toks[2], path, n, "landmark id l")
            x, y, v1, _v2, _v3 = _floats(toks[3:], path, n, spec)
            if v1 <= 0:
                raise DatasetFormatError(path, n, f"a positive variance v1 in {spec!r}", repr(s[:80]))
            obs.append(_Obs(i, lm, math.hypot(x, y), math.atan2(y, x), math.sqrt(v1), math.sqrt(v1 / 10.0), n))
        else:  # BR
            i = _int(toks[1], path, n, "pose id i")
            lm = _int(toks[2], path, n, "landmark id l")
            b, r, sb, sr = _floats(toks[3:], path, n, spec)
            if r < 0 or sb <= 0 or sr <= 0:
                raise DatasetFormatError(path, n, f"range >= 0 and positive sigmas in {spec!r}", repr(s[:80]))
            obs.append(_Obs(i, lm, r, math.atan2(math.sin(b), math.cos(b)), sr, sb, n))
    if not edges:
        raise DatasetFormatError(path, None, "at least one odometry line (ODOMETRY, EDGE2 or EDGE_SE2)", "none")
    return edges, obs, vertices, counts, crlf


def _chain(edges: list[_Edge]) -> tuple[list[int], list[_Edge], list[_Edge]]:
    """Poses in chain order, the chain's edges, and the edges off it (in file order)."""
    incoming = {e.j for e in edges}
    roots = [e.i for e in edges if e.i not in incoming]
    root = roots[0] if roots else edges[0].i
    out: dict[int, list[_Edge]] = {}
    for e in edges:
        out.setdefault(e.i, []).append(e)
    order = [root]
    seen = {root}
    used: set[int] = set()
    chain: list[_Edge] = []
    cur = root
    while True:
        nxt = next((e for e in out.get(cur, []) if e.j not in seen), None)
        if nxt is None:
            break
        chain.append(nxt)
        used.add(id(nxt))
        seen.add(nxt.j)
        order.append(nxt.j)
        cur = nxt.j
    return order, chain, [e for e in edges if id(e) not in used]


def import_gtsam_graph(
    path: str | Path,
    *,
    dt_s: float = 1.0,
    odometry_sigma: tuple[float, float, float] | None = None,
    sigma_range_m: float | None = None,
    sigma_bearing_rad: float | None = None,
) -> ImportResult:
    """Import a GTSAM ``load2D`` graph file. Sigmas given here replace the file's medians."""
    p = Path(path)
    if not dt_s > 0:
        raise ValueError(f"--dt: expected a positive number of seconds, got {dt_s}")
    edges, obs, vertices, counts, crlf = _parse(p)
    order, chain, off = _chain(edges)
    index = {pid: k for k, pid in enumerate(order)}
    skipped: Counter[str] = Counter()
    notes: list[str] = []
    if off:
        skipped["odometry edges off the chain (loop closures; not expressible as controls)"] += len(off)
        log.info("%s: %d odometry edges do not continue the chain (first at line %d)", p, len(off), off[0].line)
    on = [o for o in obs if o.pose in index]
    skipped["observations from poses off the odometry chain"] += len(obs) - len(on)
    if len(vertices) > 1 or (vertices and order[0] not in vertices):
        skipped["VERTEX lines beyond the first pose's (initial guesses, unused)"] += len(vertices) - (1 if order[0] in vertices else 0)
    initial = vertices.get(order[0], (0.0, 0.0, 0.0))

    dt_ns = int(round(dt_s * 1e9))
    c_stamps = np.arange(1, len(order), dtype=np.int64) * dt_ns
    controls = np.array([e.delta for e in chain], dtype=np.float64).reshape(-1, 3)
    covs = np.array([e.cov for e in chain]).reshape(-1, 3, 3)
    diag = np.sqrt(np.diagonal(covs, axis1=1, axis2=2))
    if odometry_sigma is not None:
        cn = [float(v) for v in odometry_sigma]
        notes.append(f"odometry sigma given: {cn}")
    else:
        cn = [float(v) for v in np.median(diag, axis=0)]
        if np.ptp(diag, axis=0).max() > 1e-12 * max(1.0, diag.max()):
            notes.append(f"edge covariances differ between lines; control noise is their median std {cn}")
    offdiag = covs - np.einsum("nii->ni", covs)[..., None] * np.eye(3)
    if np.abs(offdiag).max() > 0:
        notes.append("edge covariances have off-diagonal terms; the control noise keeps the diagonal only")

    on.sort(key=lambda o: (index[o.pose], o.line))
    pose_k = np.array([index[o.pose] for o in on], dtype=np.int64)
    z = np.array([[o.r, o.b] for o in on], dtype=np.float64).reshape(-1, 2)
    ids = np.array([o.landmark for o in on], dtype=np.int64)
    if pose_k.size:
        uk, starts = np.unique(pose_k, return_index=True)
        epoch_stamps = uk.astype(np.int64) * dt_ns
        offsets = np.concatenate((starts, [pose_k.size])).astype(np.int64)
    else:
        epoch_stamps = np.zeros(0, dtype=np.int64)
        offsets = np.zeros(1, dtype=np.int64)
    srs = np.array([o.sr for o in on]) if on else np.array([0.1])
    sbs = np.array([o.sb for o in on]) if on else np.array([0.01])
    sr = float(sigma_range_m if sigma_range_m is not None else np.median(srs))
    sb = float(sigma_bearing_rad if sigma_bearing_rad is not None else np.median(sbs))
    if sigma_range_m is None and (np.ptp(srs) > 0 or np.ptp(sbs) > 0):
        notes.append(f"observation sigmas differ between lines; the sensor model uses their medians ({sr:g} m, {sb:g} rad)")
    max_range = float(math.ceil(z[:, 0].max())) if z.size else 1.0
    max_range = max(max_range, 1.0)
    fov = 2.0 * math.pi
    config = RunConfig(
        robot_id="gtsam-graph",
        motion_model=Odometry(),
        control_noise=cn,
        sensor=SensorModel(sigma_range_m=sr, sigma_bearing_rad=sb, max_range_m=max_range, fov_rad=fov),
        observations_have_ids=True,
        start_stamp_ns=0,
        initial_pose=tuple(float(v) for v in initial),
        source=f"dataset:gtsam-graph:{p.name}",
    )
    seq = Sequence(
        **sequence_fields(config),
        control_stamps_ns=c_stamps,
        controls=controls,
        epoch_stamps_ns=epoch_stamps,
        obs_offsets=offsets,
        obs_z=z,
        obs_ids=ids,
    )
    read = {f"{tag} lines": n for tag, n in counts.items() if tag in FIELDS}
    read["poses on the chain"] = len(order)
    read["landmarks"] = int(np.unique(ids).shape[0])
    if crlf:
        read["CRLF lines"] = crlf
    notes.append(f"no time in the file: pose k of the chain is at k * {dt_s:g} s; first pose id {order[0]}, last {order[-1]}")
    return ImportResult(
        config=config,
        sequence=seq,
        read=read,
        skipped=Counter({k: v for k, v in skipped.items() if v}),
        notes=notes,
        details={"pose_ids": order},
    )
