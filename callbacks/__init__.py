"""Callbacks, one concern each: evaluation every validation epoch (configurable period), and the best checkpoint."""

from callbacks.closed_loop_checkpoint import ClosedLoopCheckpoint
from callbacks.ers_evaluation import ERSEvaluation
from callbacks.generation_check import GenerationCheck
from callbacks.initial_state_pca import InitialStatePCA
from callbacks.schedule_guard import ScheduleCutWarning

__all__ = ["ClosedLoopCheckpoint", "ERSEvaluation", "GenerationCheck", "InitialStatePCA", "ScheduleCutWarning"]
