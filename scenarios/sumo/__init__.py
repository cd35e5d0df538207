"""SUMO source: roundabout, merge, intersection and grid scenarios simulated with libsumo.

Networks are built from plain XML with netconvert and cached; each stream runs its own SUMO
in a worker process (libsumo allows one simulation per process) and restarts it on faults.
"""

from scenarios.sumo.source import RECIPES, SumoConfig, SumoSource
from scenarios.sumo.stream import SumoStream

SOURCE = SumoSource()
"""The registered ``sumo`` source (see scenarios.spec.SOURCES)."""

__all__ = ["RECIPES", "SOURCE", "SumoConfig", "SumoSource", "SumoStream"]
