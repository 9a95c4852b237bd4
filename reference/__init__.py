"""sofastslam: reference layer (see docs/design.md)."""
