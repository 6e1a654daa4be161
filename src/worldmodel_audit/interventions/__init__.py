"""Intervention operators T_k(a⁺; s0, g, λ): pure edits of phase-annotated plans, and their registry."""

from worldmodel_audit.interventions.operators import FAMILIES, MM, Operator, Param, set_gripper, spread
from worldmodel_audit.interventions.registry import all_operators, get_operator

__all__ = ["FAMILIES", "MM", "Operator", "Param", "all_operators", "get_operator", "set_gripper", "spread"]
