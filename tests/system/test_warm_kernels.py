"""Every compiled kernel the firmware calls from Python is compiled (or loaded from the cache) by
``agent.kernels.warm``, the call the launcher and a real-time agent make at boot: a kernel first called
with a new type in the loop compiles there, and in real time that stalls an agent for seconds (a
read-only array is another type to numba; one did, and a real-time run lost its formation)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_SCRIPT = r"""
import json, sys, tempfile
from pathlib import Path
from numba.core.registry import CPUDispatcher
from agent import filter_kernels, kernels, shape_kernels
from deploy.params import load_scenario_file
from deploy.run.engine import run_inprocess

def signatures():
    return {f"{m.__name__}.{name}": [str(s) for s in obj.signatures]
            for m in (kernels, filter_kernels, shape_kernels) for name, obj in vars(m).items()
            if isinstance(obj, CPUDispatcher)}

kernels.warm()
warmed = signatures()
runs = [("paper", ["run.duration_s=3"]),
        ("paper", ["run.duration_s=2", "sensor.labels=true"]),
        ("square4", ["run.duration_s=2", "sensor.range_noise_m=0.01", "link.delay_s=0.1", "link.loss=0.3"]),
        ("ring20", ["run.duration_s=2", "sensor.range_noise_m=0.01"])]
for name, sets in runs:
    sc = load_scenario_file(Path(f"deploy/scenarios/{name}.toml"), sets)
    run_inprocess(sc, Path(tempfile.mkdtemp()) / "run", progress=False, record=False, figures=False)
late = {k: [s for s in v if s not in warmed.get(k, [])] for k, v in signatures().items()}
print(json.dumps({k: v for k, v in late.items() if v}))
"""


def test_warm_compiles_every_kernel_signature_the_firmware_calls():
    """A fresh process warms the kernels, then runs the paper (ranges only and labelled), square4 with
    noise, delay and loss, and ring20 (the filter's BLAS path) in process: no kernel is called with a
    type that ``warm`` did not compile."""
    res = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    late = json.loads(res.stdout.strip().splitlines()[-1])
    assert late == {}, f"kernels first compiled in the loop: {late}"
