"""The numeric libraries' own thread pools: find them, and keep the numerics on the caller.

Every OpenBLAS loaded into the process (numpy's, scipy's, OpenCV's: three copies with the
wheels we use) keeps worker threads, one per further core. For the chain's matrices (3 to
9 rows; the rod filter's 4 x 4 ``expm``) the workers buy nothing, and they cost two ways:

* after each call a worker spins waiting for more: a tight loop of 4 x 4 ``expm`` calls
  took 9.5 s of CPU in 8 s of wall time with the workers, 1.3 s without (this 2-core box);
* when the caller hands work to a worker that the kernel has not scheduled, the caller
  sleeps until it is. With two CPU hogs beside it (the browser at a booth), 50 such calls
  took 12 ms at the median and **423 ms** at the 99th percentile with the workers, 0.57 ms
  and 0.87 ms without. In the real-time loop that was a tick stalled 70-130 ms inside
  ``pade_UV_calc`` (the rod filter's first ball, ``core.predict.measurements``) while the
  worker thread burned the CPU, past the robot's 100 ms watchdog (``robot.watchdog_s``).

``one_thread()`` sets every loaded OpenBLAS (and optionally OpenCV) to one thread and
returns what restores them. Libraries loaded later are not covered: import first.
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Callable, Iterator

#: (get, set) thread-count symbols, as the OpenBLAS builds name them (64-bit interface
#: builds append "64_"; scipy's own build prefixes "scipy_").
_OPENBLAS_API = (
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)


def openblas_libs() -> list[tuple[Callable[[], int], Callable[[int], None]]]:
    """(get, set) thread-count functions of every OpenBLAS loaded in this process, found
    in /proc/self/maps (Linux; elsewhere none: the environment's OPENBLAS_NUM_THREADS)."""
    try:
        with open("/proc/self/maps") as f:
            fields = [ln.split(maxsplit=5) for ln in f]
        paths = sorted({fl[5].strip() for fl in fields
                        if len(fl) == 6 and "openblas" in fl[5].lower()})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _OPENBLAS_API:
            get, put = getattr(lib, get_name, None), getattr(lib, set_name, None)
            if get is not None and put is not None:
                get.restype, get.argtypes = ctypes.c_int, []
                put.restype, put.argtypes = None, [ctypes.c_int]
                out.append((get, put))
                break
    return out


def one_thread(opencv: bool = False) -> Callable[[], None]:
    """Every loaded OpenBLAS to one thread (``opencv``: OpenCV's pool too); returns the
    function that puts the previous counts back."""
    libs = openblas_libs()
    prev_blas = [get() for get, _ in libs]
    for _, put in libs:
        put(1)
    prev_cv = None
    if opencv:
        import cv2

        prev_cv = cv2.getNumThreads()
        cv2.setNumThreads(1)

    def restore() -> None:
        if prev_cv is not None:
            import cv2

            cv2.setNumThreads(prev_cv)
        for (_, put), n in zip(libs, prev_blas, strict=True):
            put(n)

    return restore


@contextlib.contextmanager
def one_core() -> Iterator[None]:
    """Run the numerics on the calling thread only: OpenCV and every loaded OpenBLAS
    (numpy's and scipy's; scipy.linalg is imported first so that its copy is loaded and
    limited too) set to one thread, restored afterwards."""
    import scipy.linalg  # noqa: F401

    restore = one_thread(opencv=True)
    try:
        yield
    finally:
        restore()
