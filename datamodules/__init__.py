"""DataModules for visuo-proprioceptive sequences."""

from datamodules.sequence_datamodule import SequenceDataModule, SequenceDataset
from datamodules.sequences import DataFileError, SequenceData, load_sequences, save_sequences

__all__ = ["DataFileError", "SequenceData", "SequenceDataModule", "SequenceDataset", "load_sequences",
           "save_sequences"]
