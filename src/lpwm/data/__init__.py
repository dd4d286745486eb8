"""Episode data: the on-disk format, training datasets, generators, importers and readers.

The format API is importable from here without torch; `lpwm.data.dataset` needs torch.
"""
from lpwm.data.format import (  # noqa: F401
    DataError,
    DatasetWriter,
    Episode,
    ValidationReport,
    load_episode,
    read_index,
    validate_dataset,
    write_dataset,
)
