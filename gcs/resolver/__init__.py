"""Conflict resolution by ant colony (seed Sections 2-3): pure, seeded, no I/O.

Entry points: a :class:`Problem` (from code or :func:`parse_scenario`), a
:class:`Resolver` (:class:`BasicACO`, :class:`ImprovedACO`, :class:`ImprovedPlusACO`
or :func:`make_resolver` by name), and its :class:`Plan`; :func:`plan_min_separation`
re-checks a plan independently.  Headings are in the seed convention (counter-clockwise
from +x/east).
"""

from gcs.resolver.aco import ALGORITHMS, BasicACO, ImprovedACO, ImprovedPlusACO, make_resolver
from gcs.resolver.model import Hint, Intruder, Plan, Problem, Resolver, ResolverParams, UavPlan, UavState
from gcs.resolver.scenario import parse_scenario
from gcs.resolver.separation import flying_on_min_separation, plan_min_separation, segment_min_distance

__all__ = [
    "ALGORITHMS",
    "BasicACO",
    "Hint",
    "ImprovedACO",
    "ImprovedPlusACO",
    "Intruder",
    "Plan",
    "Problem",
    "Resolver",
    "ResolverParams",
    "UavPlan",
    "UavState",
    "flying_on_min_separation",
    "make_resolver",
    "parse_scenario",
    "plan_min_separation",
    "segment_min_distance",
]
