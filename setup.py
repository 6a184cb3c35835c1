"""Builds the optional compiled kernels; everything else is in pyproject.toml.

- ``cider_pipeline/fuse/_fusekernel.c``: fusion's per-pixel work (cider_pipeline/fuse/kernel.py);
- ``cider_pipeline/model/engine/_agckernel.c``: the kernels of CPU inference, the AGC cost volume
  among them (cider_pipeline/model/engine/agckernel.py).

``optional=True``: without a working C compiler the install still succeeds (setuptools warns)
and the numpy / torch code runs instead, with the same results (cider_pipeline/ckernel.py).
The kernels are loaded with ctypes, so they need no Python headers.
"""
import sys

from setuptools import Extension, setup

# -ffp-contract=off: no fused multiply-adds, so the kernel's arithmetic is numpy's, bit for bit;
# -fno-math-errno and -fno-trapping-math change no value (they let the loops be vectorised)
flags = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
setup(ext_modules=[Extension(name, [source], extra_compile_args=flags, optional=True) for name, source in (
    ("cider_pipeline.fuse._fusekernel", "cider_pipeline/fuse/_fusekernel.c"),
    ("cider_pipeline.model.engine._agckernel", "cider_pipeline/model/engine/_agckernel.c"))])
