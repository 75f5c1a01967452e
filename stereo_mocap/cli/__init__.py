"""Tools: the demo, later offline processing, calibration, evaluation and benchmarks."""
