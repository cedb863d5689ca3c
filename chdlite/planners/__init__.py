"""One file per planner: diffuser.py (flat), jdm.py (joint), bhd.py and chd.py (hierarchical);
hierarchy.py holds what BHD and CHD share, base.py the Plan every planner returns."""
from chdlite.planners.base import Plan, Planner

__all__ = ["Plan", "Planner"]
