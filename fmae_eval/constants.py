"""Argoverse 2 motion-forecasting constants, with units in their names."""

from typing import Final

AV2_SCENARIO_NUM_TIMESTEPS: Final[int] = 110  # 11 s at 10 Hz
AV2_HISTORY_NUM_TIMESTEPS: Final[int] = 50  # steps 0..49
AV2_FUTURE_NUM_TIMESTEPS: Final[int] = 60  # steps 50..109
AV2_CURRENT_TIMESTEP_INDEX: Final[int] = 49  # index into the sorted distinct timesteps
AV2_SAMPLING_HZ: Final[float] = 10.0
AV2_MISS_THRESHOLD_M: Final[float] = 2.0  # a forecast misses when its final error exceeds this
AV2_CITY_NAMES: Final[tuple[str, ...]] = (
    "austin",
    "dearborn",
    "miami",
    "palo-alto",
    "pittsburgh",
    "washington-dc",
)
CENTERLINE_NUM_POINTS: Final[int] = 20
