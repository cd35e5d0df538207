"""The determinism tests on the other SIMD code paths of this machine's CPU: torch's kernels
for AVX2 and for no vector extension (``ATEN_CPU_CAPABILITY``), which other x86-64 CPUs take
natively (an AMD EPYC without AVX-512 takes avx2). What the README promises about the same seed
and about chunk and batch sizes must hold on each of them, not only on the fastest."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("capability", ["avx2", "default"])
def test_the_determinism_tests_pass_on_each_cpu_code_path(capability):
    env = os.environ | {"ATEN_CPU_CAPABILITY": capability, "SDL_VIDEODRIVER": "dummy"}
    probe = [sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"]
    in_force = subprocess.run(probe, capture_output=True, text=True, env=env, check=True)
    assert in_force.stdout.strip() == capability.upper()  # torch took the code path asked for
    marked = sorted(  # collect only the files that mark one: the whole suite takes 8 s more
        str(path.relative_to(ROOT))
        for path in (ROOT / "tests").rglob("test_*.py")
        if "mark.determinism" in path.read_text()
    )
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-m", "determinism", "-p", "no:randomly", *marked],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-3000:]
    summary = done.stdout.splitlines()[-1]  # "N passed, M deselected in S s"
    assert int(summary.split(" passed")[0].split()[-1]) >= 20, summary
