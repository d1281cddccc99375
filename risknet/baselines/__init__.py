"""Classic risk measures beside the RiskNet field, each listed in ``risknet.measures``.

- ``lane``: TTC, THW and DRAC for follower/leader pairs, 1-D along the lane,
  as SUMO's SSM device defines them;
- ``ttc2d``: 2-D time to collision of the two oriented boxes;
- ``rss``: RSS safe distances and margins (ad-rss-lib formulas);
- ``drf``: Kolekar et al.'s driver's risk field, the paper's "NC Field".

Each module defines its functions and its ``MEASURE`` (columns, unit,
direction) and imports nothing from ``risknet.measures``; the registry and
the column order are ``risknet.measures.ALL_MEASURES``.
"""

from risknet.baselines import drf, lane, rss, ttc2d
from risknet.baselines.drf import DRFParams
from risknet.baselines.rss import RSSParams

__all__ = ["DRFParams", "RSSParams", "drf", "lane", "rss", "ttc2d"]
