"""Data: the VRS clip format, datasets, SimVRS generation and DROID import."""

from acrossvam_core.data.dataset import Clip, Dataset, open_dataset
from acrossvam_core.data.format import ClipRecord, DataError

__all__ = ["Clip", "ClipRecord", "DataError", "Dataset", "open_dataset"]
