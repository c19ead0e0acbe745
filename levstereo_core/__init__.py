"""levstereo core: LiDAR-event stereo fusion without ROS.

Everything here is plain Python + numpy/numba/torch; no rclpy import is allowed in this package.
Time is int64 nanoseconds throughout.
"""
import os as _os
import tempfile as _tempfile

__version__ = "0.1.0"


def _configure_numba_cache() -> None:
    # numba's cache=True writes next to the source by default; an install prefix may be read-only,
    # so point it at a writable per-user directory unless the user chose one.
    if "NUMBA_CACHE_DIR" in _os.environ:
        return
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    path = _os.path.join(base, "levstereo", "numba")
    try:
        _os.makedirs(path, exist_ok=True)
    except OSError:
        path = _os.path.join(_tempfile.gettempdir(), "levstereo-numba")
        _os.makedirs(path, exist_ok=True)
    _os.environ["NUMBA_CACHE_DIR"] = path


_configure_numba_cache()
