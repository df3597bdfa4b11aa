"""Skip markers for tests that need something of the CPU."""

import pytest

from rdn_kornia.cpu import bf16_kernels, compile_supported, int8_supported

#: bfloat16 convolutions exist only on CPUs with oneDNN's bf16 kernels; elsewhere the refusal is tested instead
needs_bf16 = pytest.mark.skipif(
    not bf16_kernels(), reason="this CPU has no oneDNN bfloat16 convolutions (AMX, AVX-512 BW/VL/DQ or AVX-NE-CONVERT)"
)

#: inductor's compiled FEN is refused where ATEN_CPU_CAPABILITY restricts an AVX-512 CPU (tests/test_cpu.py)
needs_compile = pytest.mark.skipif(
    not compile_supported(), reason="compile=True is refused under ATEN_CPU_CAPABILITY below this CPU's AVX-512"
)

#: oneDNN's int8 convolutions exist on x86-64 builds of torch with oneDNN; elsewhere the refusal is tested instead
needs_int8 = pytest.mark.skipif(not int8_supported(), reason="no oneDNN int8 convolutions here (x86-64 and oneDNN)")
