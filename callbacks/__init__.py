"""Evaluation callbacks, each validation epoch (configurable period): one concern each."""

from callbacks.ers_evaluation import ERSEvaluation
from callbacks.generation_check import GenerationCheck
from callbacks.initial_state_pca import InitialStatePCA

__all__ = ["ERSEvaluation", "GenerationCheck", "InitialStatePCA"]
