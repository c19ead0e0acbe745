"""Dataset readers (DSEC, M3ED) and exact-layout synthetic fixtures; every time returned is int64 ns."""
from .errors import DatasetFormatError

__all__ = ["DatasetFormatError"]
