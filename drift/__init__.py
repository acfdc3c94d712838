"""DRIFT experiment framework: embedded benchmark, PDM scoring, DRIFT planner, ablations."""

__version__ = "0.1.0"
