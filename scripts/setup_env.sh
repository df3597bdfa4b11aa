#!/usr/bin/env bash
# Create (or reuse) .venv and install rdn_kornia into it. Sourced by main.sh and test.sh.
# torch is installed first, pinned by TORCH_SPEC (default: torch==2.13.0, a CPU build on our machines), so that the
# package's `torch>=2.4` requirement is already met and pip pulls no multi-GB CUDA build. Users with GPUs can set
# TORCH_SPEC to the build they want (or pre-install torch) before running.
set -euo pipefail
VENV=${VENV:-.venv}
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
. "$VENV/bin/activate"
python -m pip install -q --upgrade pip
python -c "import torch" 2>/dev/null || python -m pip install -q "${TORCH_SPEC:-torch==2.13.0}"
python -m pip install -q -e ".[${EXTRAS:-dev}]"
# pyrender (the render extra) pins PyOpenGL 3.1.0, whose OSMesa lacks the contexts pyrender opens: take 3.1.7
if python -m pip show -q pyrender >/dev/null 2>&1 && [ "$(python -m pip show PyOpenGL | sed -n 's/^Version: //p')" != 3.1.7 ]; then
    python -m pip install -q "PyOpenGL==3.1.7"
fi
