"""What a classical run loads: no torch, no plotting library (their imports cost more than a short run)."""
from __future__ import annotations

import json
import subprocess
import sys

from egomotion.data.sample import sample_root

PROBE = """
import json, sys
from egomotion.cli import main
code = main(["run", "--data", sys.argv[1], "--sequence", "06", "--max-frames", "3", "--out", sys.argv[2], "--quiet"])
print(json.dumps({"code": code, "loaded": sorted(m for m in ("torch", "matplotlib", "onnxruntime") if m in sys.modules)}))
"""


def test_a_classical_run_never_imports_torch_or_matplotlib(tmp_path):
    done = subprocess.run([sys.executable, "-c", PROBE, str(sample_root()), str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report == {"code": 0, "loaded": []}
    assert (tmp_path / "out" / "trajectory.png").stat().st_size > 10_000  # the picture is still drawn
