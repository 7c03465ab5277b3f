"""DataModules for visuo-proprioceptive sequences: recorded `.npz` files and MuJoCo-simulated primitives."""

from datamodules.primitives_datamodule import PrimitivesDataModule
from datamodules.sequence_datamodule import SequenceDataModule, SequenceDataset
from datamodules.sequences import DataFileError, SequenceData, load_sequences, save_sequences

__all__ = [
    "DataFileError",
    "PrimitivesDataModule",
    "SequenceData",
    "SequenceDataModule",
    "SequenceDataset",
    "load_sequences",
    "save_sequences",
]
