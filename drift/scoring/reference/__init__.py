"""Reference PDM scorer: a readable port of NAVSIM (pdm_score, metrics, comfort, simulation,
PDM-Closed, route correction), one scene at a time, mirroring navsim.md line by line so it can be
checked against the text and the official golden outputs (tests/test_scoring_golden.py)."""
