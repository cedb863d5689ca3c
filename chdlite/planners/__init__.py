"""One file per planner: diffuser.py (flat), jdm.py (joint), later bhd.py and chd.py."""
from chdlite.planners.base import Plan, Planner

__all__ = ["Plan", "Planner"]
