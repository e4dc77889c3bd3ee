"""Experiment plans as data, and their validation against a bench (issue 9).

``model``: the pydantic plan and its steps (files, API bodies, JSON Schema); ``validate``: the
expansion of repeats and sweeps into concrete steps, and the checks of every one against a
bench before anything moves. A run engine executes ``expand(plan)``.
"""

from backend.plans.model import Plan, PlanFileError, read_plan_file
from backend.plans.validate import (
    ConcreteStep,
    PlanError,
    PlanReport,
    Problem,
    expand,
    validate_plan,
    validate_plan_file,
)

__all__ = [
    "ConcreteStep",
    "Plan",
    "PlanError",
    "PlanFileError",
    "PlanReport",
    "Problem",
    "expand",
    "read_plan_file",
    "validate_plan",
    "validate_plan_file",
]
