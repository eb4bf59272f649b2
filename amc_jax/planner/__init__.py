"""Hierarchical planner: subtask vocabulary constraint, fixed prompt template, memory anchor, 1 Hz loop.

`core` (no torch): Memory, Evidence, PlannerState, render_prompt, constrain, Planner, planner_subtask_source.
`scripted`: task-state readers of the built-in simulation and the scripted backend.
`hf`: TransformersPlanner, a constrained causal-LM backend (imports torch / transformers lazily).
`boundary_eval`: boundary-level evaluation (correct next subtask within five queries).
"""

from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Memory
from amc_jax.planner.core import Planner
from amc_jax.planner.core import PlannerBackend
from amc_jax.planner.core import PlannerOutput
from amc_jax.planner.core import PlannerState
from amc_jax.planner.core import Proposal
from amc_jax.planner.core import TaskStateReader
from amc_jax.planner.core import constrain
from amc_jax.planner.core import planner_subtask_source
from amc_jax.planner.core import render_prompt
from amc_jax.planner.core import update_memory

__all__ = [
    "Evidence",
    "Memory",
    "Planner",
    "PlannerBackend",
    "PlannerOutput",
    "PlannerState",
    "Proposal",
    "TaskStateReader",
    "constrain",
    "planner_subtask_source",
    "render_prompt",
    "update_memory",
]
