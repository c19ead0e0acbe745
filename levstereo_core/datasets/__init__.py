"""Dataset readers (DSEC, M3ED) and exact-layout synthetic fixtures (:mod:`.fixtures`).

Every time these readers return is int64 nanoseconds on the dataset clock; the files' microseconds stay inside.
Anything that does not match the documented layout raises :class:`DatasetFormatError` naming the file and field.

* :class:`~levstereo_core.datasets.dsec.DsecSequence` — a DSEC sequence folder;
* :class:`~levstereo_core.datasets.m3ed.M3edSequence` — an M3ED ``*_data.h5`` (+ ``*_depth_gt.h5``);
* records: :class:`DisparityFrame`, :class:`LidarScan`, :class:`RawCameraModel` (hint maps are
  :class:`levstereo_core.geometry.HintMap`).
"""
from .errors import DatasetFormatError
from .records import DisparityFrame, LidarScan, RawCameraModel

__all__ = ["DatasetFormatError", "DisparityFrame", "LidarScan", "RawCameraModel", "DsecSequence", "M3edSequence"]


def __getattr__(name):  # the readers pull in h5py/OpenCV: import them on first use
    if name == "DsecSequence":
        from .dsec import DsecSequence

        return DsecSequence
    if name == "M3edSequence":
        from .m3ed import M3edSequence

        return M3edSequence
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
