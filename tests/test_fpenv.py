"""The floating point is pinned the same on every x86-64-v3 machine (skillbus.fpenv):
what a CPU's own kernels would change, the pinning undoes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from skillbus import fpenv

from .conftest import ROOT

# The imitation of Sect. 5.1 and its first roll-out: last-bit sensitive (a roll-out of the
# ideal UR5 changes its smoothness cost by 6 % for weights changed by 1e-15).
PROBE = """
import hashlib, json
import skillbus
from skillbus.fpenv import describe
from skillbus.learn.rollout import rollout
from skillbus.task.spec import load_task
from skillbus.learn.loop import imitate, task_demos
task = load_task("tasks/paper_5_1.toml")
promp = imitate(task, task_demos(task))
r = rollout(task, promp.mean)
print(json.dumps({"weights": hashlib.sha256(promp.mean.tobytes()).hexdigest(), "smoothness": r.cost.parts["smoothness"].hex(),
                  "env": describe()}))
"""

pinnable = pytest.mark.skipif(not fpenv._STATE["pinned"], reason=f"not pinned here: {fpenv._STATE['reason']}")


def _probe(**env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES",
                                                               "OPENBLAS_NUM_THREADS", "SKILLBUS_NATIVE_FLOAT")}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, cwd=ROOT,
                         env={**clean, **env}, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pinnable
def test_this_process_is_pinned():
    d = fpenv.describe()
    assert d["pinned"] and d["blas_core"] == fpenv.BLAS_CORE and d["numpy_simd"] == "X86_V3", d


@pytest.mark.slow
@pinnable
def test_other_kernels_change_the_results_and_the_pinning_undoes_it():
    pinned = _probe()
    # Sandybridge: OpenBLAS's AVX kernels, as an older or differently detected CPU runs.
    native_other = _probe(OPENBLAS_CORETYPE="Sandybridge", SKILLBUS_NATIVE_FLOAT="1")
    assert native_other["env"]["blas_core"] == "Sandybridge" and not native_other["env"]["pinned"]
    assert native_other["weights"] != pinned["weights"]  # the kernels matter, to the last bit and beyond
    overridden = _probe(OPENBLAS_CORETYPE="Sandybridge")
    assert overridden["env"]["pinned"] and overridden["env"]["blas_core"] == fpenv.BLAS_CORE
    assert (overridden["weights"], overridden["smoothness"]) == (pinned["weights"], pinned["smoothness"])
