"""Start-up cost: each command imports what it needs when it needs it. Help screens and `info`
never import torch (2 s), scikit-learn (0.9 s) or scipy (0.45 s)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "demo.mcap"
HEAVY = ("torch", "sklearn", "scipy", "onnxruntime", "onnx")

# Runs the CLI in this interpreter, then prints which heavy modules it imported.
_PROBE = """
import json, sys
from workbench.cli import app
try:
    app(sys.argv[1:], prog_name="workbench")
except BaseException:
    pass
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


def _imported(*args: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", _PROBE.format(heavy=HEAVY), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("args", [("--help",), ("annotate", "--help"), ("export", "--help"),
                                  ("batch", "--help"), ("eval", "--help")],
                         ids=lambda a: " ".join(a))
def test_help_imports_no_heavy_library(args):
    """`workbench [COMMAND] --help` imports none of torch, scikit-learn, scipy or ONNX."""
    assert _imported(*args) == []


def test_the_probe_sees_a_command_that_loads_the_network():
    """The probe is no blind spot: `export` (which loads a checkpoint) shows torch."""
    assert "torch" in _imported("export", str(ROOT / "missing.safetensors"))


def test_info_imports_no_heavy_library():
    """`workbench info LOG` reads the log without torch, scikit-learn, scipy or ONNX."""
    assert DEMO.exists()
    assert _imported("info", str(DEMO)) == []


def test_the_rigid_method_annotates_without_torch(tmp_path):
    """`annotate --method rigid` runs no network: the whole run imports no torch (nor ONNX), and
    the output is written."""
    out = tmp_path / "demo.motion.mcap"
    got = _imported("annotate", str(DEMO), "-o", str(out), "--method", "rigid", "--end", "1.5",
                    "--quiet")
    assert out.is_file()
    assert "torch" not in got and "onnxruntime" not in got
    assert "scipy" in got  # it did run the check
