"""Dataset importers: real logs to the project's MCAP format (``sofastslam import``).

- :func:`import_mrclam` (UTIAS MRCLAM, one robot), :func:`import_victoria` (ACFR Victoria Park,
  RFS-SLAM's extracted tree detections), :func:`import_gtsam_graph` (GTSAM ``load2D`` text).
- Each returns an :class:`ImportResult` (config, arrays, what was read and skipped);
  :func:`write_result` writes it atomically. Malformed input raises :class:`DatasetFormatError`
  naming the file, the line and what was expected.
"""

from .common import DatasetFormatError, ImportResult, write_result
from .gtsam_graph import import_gtsam_graph
from .mrclam import import_mrclam
from .victoria import import_victoria

__all__ = ["DatasetFormatError", "ImportResult", "write_result", "import_mrclam", "import_victoria", "import_gtsam_graph"]
