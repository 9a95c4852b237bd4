"""A recording's channels and chunk compressions (split from ``service/recorder_writer.py``, which
re-exports them): the input topics of the log format, the outputs, the live cross-check's outputs, and the
compressions a recording may use (docs/recording.md, "Channels" and "Compression")."""

from __future__ import annotations

from mcap.writer import CompressionType

from .mcaplog import TOPICS
from .messages import SCHEMA_NAMES, MapEstimate, PoseEstimate
from .messages_crosscheck import CROSSCHECK_SCHEMA_NAMES, CrosscheckReport, ReferencePose

__all__ = ["OUTPUT_TOPICS", "CROSSCHECK_TOPICS", "INPUT_TOPICS", "COMPRESSIONS"]

#: output topic -> schema name
OUTPUT_TOPICS: dict[str, str] = {
    "/slam/estimate": SCHEMA_NAMES[PoseEstimate],
    "/slam/map": SCHEMA_NAMES[MapEstimate],
    "/slam/pose": "foxglove.PoseInFrame",
    "/slam/path": "foxglove.PosesInFrame",
    "/slam/landmarks": "foxglove.SceneUpdate",
}
#: the live cross-check's output topics -> schema name (docs/crosscheck-live.md); every recording has
#: these channels, empty while the cross-check is off
CROSSCHECK_TOPICS: dict[str, str] = {
    "/reference/estimate": CROSSCHECK_SCHEMA_NAMES[ReferencePose],
    "/reference/pose": "foxglove.PoseInFrame",
    "/crosscheck": CROSSCHECK_SCHEMA_NAMES[CrosscheckReport],
}
_CROSSCHECK_MODELS = {"/reference/estimate": ReferencePose, "/crosscheck": CrosscheckReport}
#: input topic -> model (the log format's channels)
INPUT_TOPICS: dict[str, type] = dict(TOPICS)
#: a recording's chunk compression -> mcap's (docs/recording.md, "Compression"): zstd at the library's level 3
#: (the default: the smallest files), lz4 (about 0.5x zstd's compression CPU, files about 1.45x larger), none
_COMPRESSION_TYPES: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
COMPRESSIONS: tuple[str, ...] = tuple(_COMPRESSION_TYPES)
