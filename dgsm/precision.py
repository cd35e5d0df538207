"""The learner's numeric precision: fp32, or bf16 on the matrix units (AMX or AVX512-BF16 on a
CPU, tensor cores on a GPU).

In bf16 the matrix products and convolutions run in bf16 under ``torch.autocast``; the weights
(and so their gradients, the projection and the QP) stay fp32, and the model's outputs are
cast back to fp32 before the loss, so the NLL is computed in fp32.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import torch

from dgsm.errors import DgsmError

PRECISIONS = ("auto", "fp32", "bf16")
"""``auto``: bf16 where the device multiplies bf16 matrices natively, fp32 elsewhere."""
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
_CPU_BF16_FLAGS = {"amx_bf16", "avx512_bf16"}
CPUINFO = Path("/proc/cpuinfo")


def native_bf16(device: str | torch.device) -> bool:
    """Whether ``device`` multiplies bf16 matrices in hardware: a CUDA device that supports
    bf16, or a CPU whose flags (``/proc/cpuinfo``) include AMX-BF16 or AVX512-BF16."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    try:
        text = CPUINFO.read_text()
    except OSError:
        return False
    flags = next((line for line in text.splitlines() if line.startswith("flags")), "")
    return bool(_CPU_BF16_FLAGS & set(flags.split()))


def resolve_precision(name: str, device: str | torch.device) -> str:
    """``fp32`` or ``bf16``: ``name`` itself, or for ``auto`` what ``native_bf16`` says;
    DgsmError for another name."""
    if name not in PRECISIONS:
        raise DgsmError(f"option precision {name!r} not one of {', '.join(PRECISIONS)}")
    if name != "auto":
        return name
    return "bf16" if native_bf16(device) else "fp32"


@contextlib.contextmanager
def autocast(dtype: torch.dtype, device: str | torch.device) -> Iterator[None]:
    """Matrix products and convolutions in ``dtype`` for the block (nothing changes for
    fp32)."""
    kind = torch.device(device).type
    with torch.autocast(kind, dtype=dtype, enabled=dtype != torch.float32):
        yield
