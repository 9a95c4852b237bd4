"""Uploaded logs: streamed to disk under a size limit, then checked before they are accepted.

:func:`receive_body` writes a request body to a file while counting bytes, refusing at
once when ``Content-Length`` declares too much and aborting mid-stream when a chunked
body grows past the limit (:class:`UploadTooLarge` -> HTTP 413).

:func:`check_log` decides whether a file is a log the scorer can read
(:class:`UploadRejected` -> HTTP 422, with the reason): one pass of the bounded, verifying
reader :class:`service.mcap_guard.VerifiedMcap` (record sizes capped, chunks decompressed
by a streaming decompressor that stops at the declared size, chunk, data section and
summary CRCs checked, a corrupt chunk named by its byte offset), decoding every message
of the known topics strictly as it goes (:class:`service.mcap_guard_log.LogTally`: counts,
not the log, stay in memory), then the checks of ``sequence_from_log`` (a run config; every
control fits its motion model) and at least one control. Only a clean truncation (writer
killed: no footer, every complete record valid) is accepted with ``recovered``.
``docs/uploads.md`` lists the limits and the reasons a log is refused.

ROS 2 bags (docs/rosbag2.md): an upload whose MCAP profile is ``ros2`` is converted to a log
first (:func:`convert_if_bag`, by the same bounded, verifying pass), with the topic mapping of a
:class:`BagForm` (form fields of a ``multipart/form-data`` upload, read by :func:`read_form` from
the already size-limited body on disk; defaults otherwise), and the log is then checked as above.
"""

from __future__ import annotations

import logging
import math
import shutil
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.datastructures import Headers, UploadFile
from starlette.requests import Request

from .mcap_guard import GuardLimits, VerifiedMcap
from .mcap_guard_log import LogTally
from .mcap_guard_records import MCAP_MAGIC
from .mcaplog import LogError
from .messages import MessageError

__all__ = [
    "MCAP_MAGIC", "UploadTooLarge", "UploadRejected", "LogCheck", "BagForm", "receive_body", "read_form",
    "check_log", "convert_if_bag",
]

log = logging.getLogger(__name__)


class UploadTooLarge(Exception):
    """The body is larger than the configured limit."""

    def __init__(self, limit: int, declared: int | None = None) -> None:
        what = f"declares {declared} bytes" if declared is not None else "grew past the limit while streaming"
        super().__init__(f"upload too large: the body {what}; expected at most {limit} bytes")
        self.limit = limit


class UploadRejected(ValueError):
    """The file is not a log that can be scored; the text says what was expected."""


@dataclass(frozen=True)
class LogCheck:
    """What the check learnt about an accepted log."""

    bytes: int
    robot_id: str
    estimator: str
    particles: int
    seed: int | None
    controls: int
    observation_epochs: int
    truth: int
    has_true_map: bool
    recovered: bool


async def receive_body(request: Request, dest: Path, max_bytes: int) -> int:
    """Stream ``request``'s body into a new file ``dest``; the number of bytes written.

    Raises :class:`UploadTooLarge` before reading anything when ``Content-Length`` is over
    ``max_bytes``, and as soon as the streamed body passes it. The caller removes ``dest``.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n_declared = int(declared)
        except ValueError:
            raise UploadRejected(f"Content-Length {declared!r}: expected a whole number of bytes") from None
        if n_declared > max_bytes:
            raise UploadTooLarge(max_bytes, n_declared)
    n = 0
    with open(dest, "xb") as f:
        async for chunk in request.stream():
            n += len(chunk)
            if n > max_bytes:
                raise UploadTooLarge(max_bytes)
            f.write(chunk)
    return n


def check_log(
    path: str | Path,
    *,
    max_record_bytes: int = 64 * 1024 * 1024,
    max_decompressed_bytes: int = 2 * 1024**3,
    label: str = "upload",
) -> LogCheck:
    """Check that ``path`` is a sofastslam MCAP log that can be scored; raises :class:`UploadRejected`.

    ``max_record_bytes`` caps every record and every chunk's uncompressed content,
    ``max_decompressed_bytes`` all chunks' together. Messages name ``label``, never the path.
    """
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        shown = head[:8].hex() if head else "an empty body"
        raise UploadRejected(f"{label}: expected an MCAP file starting with magic 894d434150300d0a, got {shown}")
    limits = GuardLimits(max_record_bytes=max_record_bytes, max_decompressed_bytes=max_decompressed_bytes)
    vm = VerifiedMcap(p, limits)
    tally = LogTally(label)
    try:
        for channel, message in vm.messages():
            tally.add(channel, message)
        cfg = tally.config(vm.facts.metadata)
    except (LogError, MessageError) as exc:
        raise UploadRejected(_named(exc, p, label)) from None
    if tally.controls == 0:
        raise UploadRejected(f"{label}: the log has no /control messages; expected at least one control to score")
    if vm.facts.recovered:
        log.info("%s accepted as a truncated log (cut at %s)", label, vm.facts.cut_at)
    return LogCheck(
        bytes=size,
        robot_id=cfg.robot_id,
        estimator=cfg.estimator,
        particles=cfg.particles,
        seed=cfg.seed,
        controls=tally.controls,
        observation_epochs=tally.observation_epochs,
        truth=tally.truth,
        has_true_map=tally.has_true_map,
        recovered=vm.facts.recovered,
    )


def _named(exc: Exception, path: Path, label: str) -> str:
    """The error text with ``label`` in place of any server path, prefixed with the label once."""
    text = str(exc).replace(str(path), label).replace(path.name, label)
    return text if text.startswith(label) else f"{label}: {text}"


Topic = Annotated[str, Field(pattern=r"^/[A-Za-z0-9_/~{}]{1,254}$", description="a ROS 2 topic name")]
FORM_FIELD_BYTES = 1024  # any text field of a multipart upload


class BagForm(BaseModel):
    """The topic mapping (and what a bag may not say) of an uploaded ROS 2 bag: multipart form fields."""

    model_config = ConfigDict(extra="forbid")
    odom: Topic = Field(default="/odom", description="nav_msgs/msg/Odometry topic")
    landmarks: Topic = Field(default="/landmarks", description="sofastslam_msgs/msg/RangeBearingArray topic")
    truth: Topic | None = Field(default=None, description="truth topic (Odometry or PoseStamped); default /truth when the bag has it")
    control_noise: Annotated[str, Field(max_length=200, description="dx,dy,dtheta std per control (m, m, rad)")] | None = None
    sigma_range: Annotated[float, Field(gt=0, le=1e6)] | None = Field(default=None, description="range std, m")
    sigma_bearing: Annotated[float, Field(gt=0, le=2 * math.pi)] | None = Field(default=None, description="bearing std, rad")
    max_range: Annotated[float, Field(gt=0, le=1e9)] | None = Field(default=None, description="sensor max range, m")
    fov: Annotated[float, Field(gt=0, le=2 * math.pi)] | None = Field(default=None, description="sensor field of view, rad")
    initial_pose: Literal["odom", "truth"] = "odom"
    stamps: Literal["header", "log"] = "header"

    def noise(self) -> tuple[float, float, float] | None:
        if self.control_noise is None:
            return None
        try:
            vals = tuple(float(v) for v in self.control_noise.split(","))
        except ValueError:
            vals = ()
        if len(vals) != 3 or not all(math.isfinite(v) and 0 <= v <= 1e6 for v in vals):
            raise UploadRejected(f"control_noise {self.control_noise!r}: expected three comma-separated numbers >= 0 (dx,dy,dtheta)")
        return vals  # type: ignore[return-value]


def form_model(fields: dict[str, str]) -> BagForm:
    """The mapping from form fields; :class:`UploadRejected` naming the bad field."""
    try:
        return BagForm.model_validate(fields)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "form"
        raise UploadRejected(f"form field {where}: {first['msg']}; fields: {sorted(BagForm.model_fields)}") from None


async def _file_chunks(path: Path) -> AsyncIterator[bytes]:
    with open(path, "rb") as f:
        while chunk := f.read(1 << 16):
            yield chunk


async def read_form(headers: Headers, body: Path, dest: Path) -> dict[str, str]:
    """Parse the ``multipart/form-data`` body saved at ``body``: its one file part (``file``) goes to ``dest``.

    Starlette's parser (python-multipart) reads the body from disk, so its size is the one
    :func:`receive_body` allowed; at most one file, 16 fields of at most 1 KiB each. Returns the
    text fields; :class:`UploadRejected` when the form is not one.
    """
    from starlette.formparsers import MultiPartException, MultiPartParser

    parser = MultiPartParser(headers, _file_chunks(body), max_files=1, max_fields=16, max_part_size=FORM_FIELD_BYTES)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise UploadRejected(f"multipart upload: {exc}; expected a 'file' part and text fields") from None
    try:
        files = [(k, v) for k, v in form.multi_items() if isinstance(v, UploadFile)]
        if len(files) != 1 or files[0][0] != "file":
            raise UploadRejected(f"multipart upload: file parts {[k for k, _ in files]}; expected exactly one, named 'file'")
        with open(dest, "xb") as out:
            shutil.copyfileobj(files[0][1].file, out, 1 << 20)
        fields: dict[str, str] = {}
        for k, v in form.multi_items():
            if isinstance(v, str):
                if k in fields:
                    raise UploadRejected(f"multipart upload: field {k!r} given twice; expected each at most once")
                fields[k] = v
        return fields
    finally:
        await form.close()


def convert_if_bag(
    path: Path,
    dest: Path,
    form: dict[str, str],
    *,
    max_record_bytes: int,
    max_decompressed_bytes: int,
    label: str = "upload",
) -> Path:
    """``dest`` holding the log converted from the ROS 2 bag ``path``, or ``path`` itself when it is not a bag.

    Form fields are only for bags (:class:`UploadRejected` otherwise, and for any bag that cannot be
    converted, naming what was expected).
    """
    from .rosbag2_decode import BagError
    from .rosbag2_log import BagOptions, BagTopics
    from .rosbag2_upload import ROS2_PROFILE, convert_bag_upload, mcap_profile

    if mcap_profile(path, max_record_bytes) != ROS2_PROFILE:
        if form:
            raise UploadRejected(
                f"{label}: form fields {sorted(form)} apply to a ROS 2 bag (MCAP profile 'ros2'); this upload is not one"
            )
        return path
    spec = form_model(form)
    topics = BagTopics(
        odom=spec.odom, landmarks=spec.landmarks, truth=spec.truth or "/truth", truth_optional=spec.truth is None
    )
    options = BagOptions(
        control_noise=spec.noise(),
        sigma_range_m=spec.sigma_range,
        sigma_bearing_rad=spec.sigma_bearing,
        max_range_m=spec.max_range,
        fov_rad=spec.fov,
        initial_pose=spec.initial_pose,
        stamps=spec.stamps,
        name=label,
    )
    limits = GuardLimits(max_record_bytes=max_record_bytes, max_decompressed_bytes=max_decompressed_bytes)
    try:
        convert_bag_upload(path, dest, topics, options, limits, label=label)
    except (BagError, LogError, MessageError) as exc:
        dest.unlink(missing_ok=True)
        raise UploadRejected(_named(exc, path, label)) from None
    return dest
