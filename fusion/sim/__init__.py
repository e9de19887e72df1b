"""The simulator that stands in for the rig and for the data set we do not have."""

from fusion.sim.collect import CollectionReport, collect, simulate_many
from fusion.sim.config import ProtocolConfig, SimConfig
from fusion.sim.episode import SimOutcome, simulate_trial
from fusion.sim.objects import ObjectSpec, Shape, load_objects, paper_objects, select_objects
from fusion.sim.protocols import TrialSpec, experiment_grid, paper_grid, sampled_trials

__all__ = [
    "CollectionReport", "ObjectSpec", "ProtocolConfig", "Shape", "SimConfig", "SimOutcome", "TrialSpec",
    "collect", "experiment_grid", "load_objects", "paper_grid", "paper_objects", "sampled_trials",
    "select_objects", "simulate_many", "simulate_trial",
]
