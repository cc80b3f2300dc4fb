"""Pictures people would rather look at: overlays, plots, confusion matrices."""
