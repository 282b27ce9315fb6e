"""Data: AcrossVAM clip folders, datasets, SimVRS generation and the DROID, LeRobot and video imports."""

from acrossvam_core.data.dataset import Clip, Dataset, open_dataset
from acrossvam_core.data.format import ClipRecord, DataError

__all__ = ["Clip", "ClipRecord", "DataError", "Dataset", "open_dataset"]
