"""The truth simulator and its scenarios (see :mod:`ads.sim.truth`, :mod:`ads.sim.scenarios`)."""

from ads.sim.scenarios import SCENARIOS, Scenario, get_scenario
from ads.sim.truth import SimResult, iter_chunks, sample_stream, simulate, simulate_batch

__all__ = ["SCENARIOS", "Scenario", "get_scenario", "SimResult", "iter_chunks", "sample_stream",
           "simulate", "simulate_batch"]
