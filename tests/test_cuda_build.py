"""Every Warp module of the project compiles for the GPUs it is measured on (sm_90: H100, H200), on any machine.

The CPU tests run the kernels through Warp's CPU code generator; CUDA's is another path (tiles, block size, stack),
whose errors would otherwise show only on a GPU machine. Warp's wheel carries NVRTC, so the CUDA code is generated
and compiled here too, with no driver and no GPU: the three modules, and the one-block step at the block sizes that
``tests/test_cuda.py`` and ``hemosuction bench --step-block`` use."""

from __future__ import annotations

import pytest
import warp as wp

ARCH = 90  # H100 / H200

pytestmark = pytest.mark.skipif(ARCH not in wp.get_cuda_supported_archs(),
                                reason=f"this Warp build cannot compile CUDA code for sm_{ARCH}")


def test_staged_kernels_compile_for_cuda(tmp_path):
    """The staged step, its hand-written adjoints, the losses, the camera and the planning kernels."""
    from hemosuction.kernels import MODULE
    from hemosuction.kernels.boundary import DISCRETE_MODULE

    for name in (MODULE, DISCRETE_MODULE):
        wp.compile_aot_module(name, arch=ARCH, module_dir=tmp_path / name)
        assert any((tmp_path / name).iterdir()), f"{name}: nothing compiled for sm_{ARCH}"


@pytest.mark.parametrize("threads", [32, 256])
def test_block_step_compiles_for_cuda(tmp_path, threads):
    """The one-block step (forward and backward) at ``threads`` threads a block."""
    from hemosuction.kernels.block import BLOCK_MODULE

    options = wp.get_module(BLOCK_MODULE).options
    before = options.get("block_dim")
    options["block_dim"] = threads
    try:
        wp.compile_aot_module(BLOCK_MODULE, arch=ARCH, module_dir=tmp_path)
    finally:
        if before is None:
            options.pop("block_dim", None)
        else:
            options["block_dim"] = before
    assert any(tmp_path.iterdir()), f"{BLOCK_MODULE}: nothing compiled for sm_{ARCH} at {threads} threads"
