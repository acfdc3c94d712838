"""Metric names, weights and column orders of the PDM scorer: the one table.

Every other module (the reference and fast paths, the score files, the golden checks) reads its
names from here, so a metric is spelled, weighted and ordered in one place.
"""

from __future__ import annotations

# navsim.md §3.6–3.12 / §4.1: the sub-metric names, as NAVSIM's score files spell them
NC = "no_at_fault_collisions"
DAC = "drivable_area_compliance"
DDC = "driving_direction_compliance"
TLC = "traffic_light_compliance"
EP = "ego_progress"
TTC = "time_to_collision_within_bound"
LK = "lane_keeping"
COMFORT = "comfort"  # v1 C
HC = "history_comfort"  # v2
EC = "two_frame_extended_comfort"  # v2, from two consecutive frames
MULTIPLICATIVE_PROD = "multiplicative_metrics_prod"
PDM_SCORE = "pdm_score"
SCORE = "score"

# navsim.md §3.13: v1 weighted metrics (dict order is the order of the weighted sum)
V1_WEIGHTS = {EP: 5.0, TTC: 5.0, COMFORT: 2.0, DDC: 0.0}
V1_MULTIPLIERS = (NC, DAC)
V1_KEYS = tuple(V1_WEIGHTS) + V1_MULTIPLIERS  # the metrics of a v1 Result
# navsim.md §4.1: v2 multiplicative metrics (product in this order) and weighted metrics
V2_MULTIPLIERS = (NC, DAC, DDC, TLC)
V2_WEIGHTS = {EP: 5.0, TTC: 5.0, LK: 2.0, HC: 2.0}
EC_WEIGHT = 2.0  # navsim.md §4.1: two_frame_extended_comfort
V2_FILTERED = V2_MULTIPLIERS + tuple(V2_WEIGHTS)  # navsim.md §4.2: what the human filter rewrites

# navsim.md §5.3 [v1] score-file column order, after the unnamed index column
PDMS_COLUMNS = (NC, DAC, EP, TTC, COMFORT, DDC)
# navsim.md §5.3 [v2] one-stage column order
EPDMS_COLUMNS = (NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC)
# what the golden files' ``official`` blocks are compared on (oracle README §5)
GOLDEN_V1_KEYS = (NC, DAC, DDC, EP, TTC, COMFORT, SCORE)
GOLDEN_V2_KEYS = (NC, DAC, DDC, TLC, EP, TTC, LK, HC, MULTIPLICATIVE_PROD, PDM_SCORE, EC, SCORE)
