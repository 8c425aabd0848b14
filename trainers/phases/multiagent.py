"""The multi-agent model's Phase: the joint winner-take-all loss and the multi-agent leaderboard's metrics
(in torch: ``trainers/multiagent.py``)."""

from __future__ import annotations

from trainers import multiagent
from trainers.phases.base import Phase

PHASE = Phase("multiagent", multiagent.MULTIAGENT_LOSS_TERMS, multiagent.BEST_METRIC, multiagent.multiagent_step,
              multiagent.validate_multiagent, multiagent.MULTIAGENT_METRIC_COLUMNS, multiagent.finish,
              line=(("AvgMinADE6", "AvgMinFDE6", "ActorMR6"),))
