"""Stereo calibration from views of a planar board: detection, view selection, fit, report."""
