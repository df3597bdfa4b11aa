"""Skip markers for tests that need something of the CPU."""

import pytest

from rdn_kornia.cpu import bf16_kernels

#: bfloat16 convolutions exist only on CPUs with oneDNN's bf16 kernels; elsewhere the refusal is tested instead
needs_bf16 = pytest.mark.skipif(
    not bf16_kernels(), reason="this CPU has no oneDNN bfloat16 convolutions (AMX, AVX-512 BW/VL/DQ or AVX-NE-CONVERT)"
)
