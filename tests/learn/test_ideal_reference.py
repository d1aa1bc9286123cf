"""The ideal profile reproduces v0.1's learning curves bit for bit (tests/data/ideal_reference.json).

The reference was written by v0.1's code (commit 9faa1d5, from before execution profiles
existed): every curve value is stored as ``float.hex`` and the final weights by their
SHA-256. Bit for bit holds only for the same floating-point kernels: the first
reference, written on a machine with AVX-512, failed on an AMD EPYC without it (up to
20 % apart after 4 updates: the roll-out is chaotic at the last bit). Since 2026-12-17
skillbus pins the kernels (skillbus.fpenv) and the reference was rewritten by 9faa1d5's
code under the same pinning (OPENBLAS_CORETYPE=Haswell, NPY_DISABLE_CPU_FEATURES=X86_V4
AVX512_ICL AVX512_SPR, OPENBLAS_NUM_THREADS=1), which gave the same bytes as its native
run on that EPYC.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from skillbus.learn.loop import learn
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = json.loads((ROOT / "tests/data/ideal_reference.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("case", REFERENCE["cases"], ids=lambda c: f"{Path(c['task']).stem}-{c['algorithm']}-s{c['seed']}")
def test_ideal_profile_reproduces_v01_curves(case):
    task = load_task(ROOT / case["task"])
    result = learn(task, case["algorithm"], case["seed"], max_updates=case["updates"])
    rows = [{k: (float(v).hex() if isinstance(v, float) else v) for k, v in row.items() if k in ref}
            for row, ref in zip(result.curve, case["curve"], strict=False)]  # the lengths: asserted next
    assert len(result.curve) == len(case["curve"])
    assert rows == case["curve"]
    assert hashlib.sha256(np.ascontiguousarray(result.weights).tobytes()).hexdigest() == case["weights_sha256"]
