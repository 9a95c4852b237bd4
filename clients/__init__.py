"""sofastslam: clients layer (see docs/design.md)."""
