"""Builds the optional compiled fusion kernel; everything else is in pyproject.toml.

``optional=True``: without a working C compiler the install still succeeds (setuptools warns)
and fusion runs its numpy code, which gives the same result (cider_pipeline/fusekernel.py).
The kernel is loaded with ctypes, so it needs no Python headers.
"""
import sys

from setuptools import Extension, setup

# -ffp-contract=off: no fused multiply-adds, so the kernel's arithmetic is numpy's, bit for bit;
# -fno-math-errno and -fno-trapping-math change no value (they let the loops be vectorised)
flags = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
setup(ext_modules=[Extension("cider_pipeline._fusekernel", ["cider_pipeline/_fusekernel.c"],
                             extra_compile_args=flags, optional=True)])
