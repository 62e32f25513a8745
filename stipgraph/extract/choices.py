"""The names stage one's settings choose among, in a module with no imports, so the command line lists them
without loading the extraction code."""

MODES = ("geometry", "visual")
"""Feature modes: geometry from the annotations alone, or visual from the decoded video frames."""
SEGMENTERS = ("gt", "maskrcnn", "stip")
"""Segmenter names of visual mode: annotated boxes, COCO Mask R-CNN, STIP's instance files."""
