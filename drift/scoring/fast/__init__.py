"""Fast PDM scorer: batched kernels over many scenes at once, the same answers as
:mod:`drift.scoring.reference` (tests/test_scoring_fast.py); the design is in :mod:`.score`.

The package's API is :func:`score_batch`, :func:`score_versions` and :func:`epdms_batch`.
"""

from drift.scoring.fast.score import epdms_batch, score_batch, score_versions

__all__ = ["epdms_batch", "score_batch", "score_versions"]
