"""The same floating point on every x86-64 machine: pinned BLAS kernels and numpy SIMD.

A roll-out of the ideal UR5 is chaotic at the last bit: weights changed by one part in
1e15 change its smoothness cost by 6 % (measured). NumPy and OpenBLAS pick
their kernels by CPU at run time (OpenBLAS per core type, NumPy's dispatch up to AVX-512
on x86-64-v4 machines), and different kernels sum in different orders: the ProMP fit and
the commanded trajectory then differ in their last bits, and so does everything after.
Measured here: forcing OpenBLAS's Sandybridge or Prescott kernels instead of this AMD
EPYC's own changed the imitation's weights and its first roll-out's costs; and the v0.1
reference curves, written on a machine with AVX-512, were not reproduced on this one
without it. A learner and its workers on different CPUs would not agree bit for bit,
and a trust check (skillbus.bus.dispatch) would quarantine an honest worker.

So, before NumPy loads, skillbus pins (on x86-64 with AVX2 and FMA, i.e. x86-64-v3:
Intel since 2013, AMD since 2015):

- ``OPENBLAS_CORETYPE=Haswell``: OpenBLAS's AVX2 kernels, which every such CPU runs;
- ``NPY_DISABLE_CPU_FEATURES``: NumPy's dispatch above x86-64-v3 (its AVX-512 paths);
- ``OPENBLAS_NUM_THREADS=1`` unless set (one worker per core; the matrices are small).

A user's own OPENBLAS_CORETYPE is overridden; ``SKILLBUS_NATIVE_FLOAT=1`` keeps every
setting as it is (then bit-identity holds only between machines with the same kernels).
Other architectures (aarch64) are left alone: their results differ from x86-64's.
This must run before anything imports NumPy: ``import skillbus`` (every entry point
does it first) calls :func:`pin`. In a process that imported NumPy first (a user's
script or notebook), the kernels are chosen already: :func:`pin` then still sets the
environment, so that every process it starts is pinned (skillbus starts its own
processes at their own module entry, never by re-importing the user's main), and warns
once; :func:`describe` says which, and run.json records it. A process started with the
pinned environment is pinned whatever it imports first.

What decides a roll-out's last bits is its process's *numeric class*
(:func:`numeric_class`): the architecture, pinned or native kernels, NumPy's version and
the SIMD targets its dispatch runs, OpenBLAS's core, PyBullet's version and skillbus's.
Two processes of one class compute the same roll-out bit for bit; of two classes, not
necessarily. Workers announce it in their credits, and a run uses only the workers of
its checker's class (skillbus.bus.dispatch, rule 10; docs/security.md).
"""

from __future__ import annotations

import functools
import os
import platform
import sys
import warnings

__all__ = ["BLAS_CORE", "NUMPY_DISABLED", "pin", "describe", "numeric_class", "pinned_environment"]

#: OpenBLAS kernels every x86-64-v3 CPU runs.
BLAS_CORE = "Haswell"
#: NumPy 2.4's dispatch targets above x86-64-v3 (numpy/_core: __cpu_dispatch__).
NUMPY_DISABLED = "X86_V4 AVX512_ICL AVX512_SPR"

_STATE = {"pinned": False, "reason": ""}


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def pinned_environment() -> dict[str, str]:
    """The variables that pin a process that sets them before NumPy loads."""
    return {"OPENBLAS_CORETYPE": BLAS_CORE, "NPY_DISABLE_CPU_FEATURES": NUMPY_DISABLED,
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}


def _inherited() -> bool:
    """Whether this process was started with the pinned environment (so NumPy, whenever it
    loaded, loaded pinned)."""
    return (os.environ.get("OPENBLAS_CORETYPE") == BLAS_CORE
            and os.environ.get("NPY_DISABLE_CPU_FEATURES") == NUMPY_DISABLED)


def pin() -> None:
    """Pin this process's floating point, or, once NumPy is loaded, the processes it starts
    (see the module docstring); idempotent."""
    if _STATE["pinned"] or _STATE["reason"]:
        return
    if os.environ.get("SKILLBUS_NATIVE_FLOAT") == "1":
        _STATE["reason"] = "SKILLBUS_NATIVE_FLOAT=1: the machine's own kernels"
        return
    if platform.machine().lower() not in ("x86_64", "amd64"):
        _STATE["reason"] = f"{platform.machine()}: only x86-64 is pinned"
        return
    if not {"avx2", "fma"} <= _cpu_flags():
        _STATE["reason"] = "this CPU lacks AVX2/FMA (x86-64-v3): its own kernels"
        return
    if "numpy" in sys.modules and not _inherited():
        # Too late for this process; not for the ones it starts (the checker, workers, pools).
        os.environ.update(pinned_environment())
        _STATE["reason"] = ("numpy was imported before skillbus: this process runs the machine's own kernels "
                            "(the processes it starts are pinned)")
        warnings.warn("skillbus: numpy was imported before skillbus, so this process's floating point is not "
                      "pinned (skillbus.fpenv); the processes skillbus starts from it are. Import skillbus first "
                      "for a learner whose own numerics are pinned too.", RuntimeWarning, stacklevel=3)
        return
    os.environ.update(pinned_environment())
    _STATE["pinned"] = True


def _openblas_core() -> str | None:
    """The core type numpy's OpenBLAS runs (its exported get_corename), if found."""
    import ctypes

    try:
        with open("/proc/self/maps") as f:
            libs = {line.split()[-1] for line in f if "openblas" in line and line.split()[-1].startswith("/")}
    except OSError:
        return None
    for path in sorted(p for p in libs if "numpy" in p) or sorted(libs):
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_corename64_", "openblas_get_corename64_", "openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode().strip()
    return None


def _numpy_dispatch() -> list[str]:
    """The SIMD targets NumPy's dispatch runs in this process (its build's, the CPU's, less
    the disabled ones)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__ as targets
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        return []
    return [t for t in targets if features.get(t)]


def describe() -> dict:
    """What this process computes with: for run.json and ``skillbus status``."""
    import numpy as np

    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        features = {}
    simd = [k for k in ("X86_V2", "X86_V3", "X86_V4") if features.get(k)]
    return {
        "pinned": bool(_STATE["pinned"]),
        "note": _STATE["reason"] or f"OpenBLAS {BLAS_CORE} kernels, NumPy dispatch up to x86-64-v3",
        "machine": platform.machine(),
        "numpy": np.__version__,
        "numpy_simd": simd[-1] if simd else "baseline",
        "blas_core": _openblas_core(),
        "numeric_class": numeric_class(),
    }


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "none"


@functools.cache
def numeric_class() -> str:
    """This process's numeric class: a short identity of what decides a roll-out's last bits.

    For example ``x86_64/pinned/numpy-2.4.6:X86_V3/openblas-Haswell/pybullet-3.2.7/skillbus-0.1.0``.
    Equal strings, bit-identical roll-outs (for the same task and weights). Loads NumPy.
    """
    import numpy as np

    dispatch = "+".join(_numpy_dispatch()) or "baseline"
    kernels = "pinned" if _STATE["pinned"] else "native"
    return (f"{platform.machine()}/{kernels}/numpy-{np.__version__}:{dispatch}/openblas-{_openblas_core() or 'none'}"
            f"/pybullet-{_version('pybullet')}/skillbus-{_version('skillbus')}")
