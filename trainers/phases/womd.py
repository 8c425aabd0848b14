"""The WOMD model's Phase: the multi-agent loss on WOMD's steps, WOMD's metrics (in torch: ``trainers/womd.py``)."""

from __future__ import annotations

from trainers import multiagent, womd
from trainers.phases.base import Phase

PHASE = Phase("womd", multiagent.MULTIAGENT_LOSS_TERMS, womd.BEST_METRIC, multiagent.multiagent_step,
              womd.validate_womd, womd.WOMD_METRIC_COLUMNS, womd.finish, line=(womd.WOMD_METRIC_COLUMNS,))
