"""ROS 2 bags (MCAP or sqlite3, CDR) to a sofastslam run: ``sofastslam import rosbag2`` (docs/rosbag2.md).

- a bag folder (``metadata.yaml`` with ``.mcap`` or ``.db3`` files, split bags included) or a lone
  ``.db3`` file is read by ``rosbags``' reader;
- a lone ``.mcap`` file is read by the same bounded, CRC-checking pass the service uses for uploaded
  bags (:func:`service.rosbag2_upload.read_bag_mcap`), so ``import`` and ``POST /v1/evaluations``
  make the same log of it.

The topics' roles (odometry, landmarks, truth) and what the bag cannot say are
:class:`~service.rosbag2_log.BagTopics` and :class:`~service.rosbag2_log.BagOptions`; the mapping
itself is :class:`~service.rosbag2_log.BagAssembler`'s. A bag that cannot be read raises
:class:`~service.rosbag2_decode.BagError` naming what was expected.
"""

from __future__ import annotations

import logging
from pathlib import Path

from service.mcap_guard import GuardLimits
from service.mcap_guard_records import McapCorrupt
from service.rosbag2_decode import BagError
from service.rosbag2_log import BagAssembler, BagConversion, BagOptions, BagTopics, custom_data_from_yaml
from service.rosbag2_upload import read_bag_mcap

from .common import ImportResult

__all__ = ["import_rosbag2", "read_bag", "LOCAL_LIMITS"]

log = logging.getLogger(__name__)

#: a local file is the user's own: the verified pass keeps its checks but not the upload size limits
LOCAL_LIMITS = GuardLimits(max_record_bytes=2**32, max_decompressed_bytes=2**62)


def _with_rosbags(path: Path, topics: BagTopics, options: BagOptions) -> BagConversion:
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.interfaces import MessageDefinitionFormat

    label = path.name
    asm = BagAssembler(topics, label, stamps=options.stamps)
    custom: dict[str, str] = {}
    meta = path / "metadata.yaml"
    if path.is_dir() and meta.is_file():
        custom = custom_data_from_yaml(meta.read_text(encoding="utf-8"))
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError) as exc:  # rosbags raises FileNotFoundError for a file metadata.yaml names
        raise BagError(f"{label}: not a readable ROS 2 bag ({exc}); expected a bag folder with metadata.yaml, a .db3 or a .mcap file") from None
    try:
        wanted = []
        for conn in reader.connections:
            fmt = {MessageDefinitionFormat.MSG: "msg", MessageDefinitionFormat.IDL: "idl"}.get(conn.msgdef.format)
            ser = getattr(conn.ext, "serialization_format", "cdr")
            if asm.connection(
                conn.topic,
                conn.msgtype,
                serialization=ser,
                definition=(conn.msgdef.data or None) if fmt else None,
                definition_format=fmt or "msg",
                digest=conn.digest or None,
            ):
                wanted.append(conn)
        asm.other_messages = sum(c.msgcount for c in reader.connections if c not in wanted)
        try:
            for conn, stamp, data in reader.messages(connections=wanted):
                asm.add(conn.topic, stamp, data)
        except ReaderError as exc:
            raise BagError(f"{label}: the bag could not be read to the end ({exc})") from None
    finally:
        reader.close()
    return asm.finish(options, custom)


def _lone_files_hint(folder: Path) -> str:
    """``" (it holds a.mcap: give that file)"`` when a folder without metadata.yaml holds storage files."""
    try:
        files = sorted(f.name for f in folder.iterdir() if f.suffix in (".mcap", ".db3") and f.is_file())
    except OSError:
        return ""
    if not files:
        return ""
    shown = ", ".join(files[:3]) + (f" and {len(files) - 3} more" if len(files) > 3 else "")
    return f" (it holds {shown}: give {'that file' if len(files) == 1 else 'one of those files'})"


def read_bag(path: str | Path, topics: BagTopics, options: BagOptions) -> BagConversion:
    """The run of the bag at ``path`` (folder, ``.db3`` or ``.mcap``); raises :class:`BagError`."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such file or folder; expected a ROS 2 bag (folder with metadata.yaml, .db3 or .mcap)")
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise BagError(f"{p}: a folder without metadata.yaml; expected a ROS 2 bag folder (metadata.yaml beside its "
                       f".mcap or .db3 files), a .db3 or a .mcap file{_lone_files_hint(p)}")
    if p.is_file() and p.suffix == ".mcap":
        try:
            return read_bag_mcap(p, topics, options, LOCAL_LIMITS, label=p.name)
        except McapCorrupt as exc:
            raise BagError(f"{p.name}: {exc}") from None
    return _with_rosbags(p, topics, options)


def import_rosbag2(path: str | Path, topics: BagTopics | None = None, options: BagOptions | None = None) -> ImportResult:
    """Import a ROS 2 bag as an :class:`~clients.importers.common.ImportResult` (write it with ``write_result``)."""
    p = Path(path)
    topics = topics or BagTopics()
    options = options or BagOptions(name=p.name)
    conv = read_bag(p, topics, options)
    log.info("%s: %d controls, %d epochs", p, conv.sequence.n_controls, conv.sequence.n_epochs)
    return ImportResult(config=conv.config, sequence=conv.sequence, read=conv.read, skipped=conv.skipped, notes=conv.notes)
