"""The networks: QMDP-Net and TransNet, one planner/filter network with two transition models.

``build_model(ModelConfig(kind=...))`` -> ``PlannerFilterNet``; see docs/models.md and docs/ARCHITECTURE.md.
"""

from transnet.models.config import ModelConfig
from transnet.models.network import PlanContext, PlannerFilterNet, build_model, count_parameters

__all__ = ["ModelConfig", "PlanContext", "PlannerFilterNet", "build_model", "count_parameters"]
