"""Loading the optional compiled kernels (cider_pipeline.ckernel): what is refused, and how."""
import logging
import os
import shutil
import sysconfig

import pytest

from cider_pipeline import ckernel
from cider_pipeline.fuse import kernel as fusekernel
from cider_pipeline.model.engine import agckernel


def test_the_kernels_are_built_where_a_compiler_is():
    """setup.py builds them as optional extensions: with a C compiler on the machine they must be
    there (a failed build would silently leave fusion and the network on their slower paths)."""
    cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()[0]  # setuptools' choice
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine")
    for module, loaded, name in ((fusekernel, fusekernel.KERNEL, "fusion"), (agckernel, agckernel.LIB, "AGC")):
        if not ckernel.disabled(module.ENV):  # (switched off on purpose: nothing to check)
            assert loaded is not None, f"the {name} kernel is not built; reinstall (pip install -e .)"


def test_switches(monkeypatch):
    for value, off in (("0", True), ("off", True), ("No", True), ("false", True), ("1", False), ("", False)):
        monkeypatch.setenv("CIDER_TEST_KERNEL", value)
        assert ckernel.disabled("CIDER_TEST_KERNEL") is off
    monkeypatch.delenv("CIDER_TEST_KERNEL")
    assert not ckernel.disabled("CIDER_TEST_KERNEL")


def test_a_switched_off_kernel_is_not_loaded(monkeypatch):
    if fusekernel.KERNEL is None:
        pytest.skip("the fusion kernel is not built")
    monkeypatch.setenv("CIDER_TEST_KERNEL", "0")
    assert ckernel.load("cider_pipeline.fuse._fusekernel", "cider_fusekernel_version", fusekernel.VERSION,
                        "CIDER_TEST_KERNEL") is None


def test_a_missing_module_is_none(caplog):
    with caplog.at_level(logging.WARNING):
        assert ckernel.load("cider_pipeline._no_such_kernel", "v", 1, "CIDER_TEST_KERNEL") is None
    assert caplog.text == ""  # not built is normal: no warning


def test_a_stale_build_is_refused_with_a_warning(caplog):
    """A built library whose interface version is not the source's (a stale build) is not used."""
    if fusekernel.KERNEL is None:
        pytest.skip("the fusion kernel is not built")
    with caplog.at_level(logging.WARNING):
        lib = ckernel.load("cider_pipeline.fuse._fusekernel", "cider_fusekernel_version", fusekernel.VERSION + 1,
                           "CIDER_TEST_KERNEL")
    assert lib is None and "stale build" in caplog.text and "_fusekernel" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):  # a library without the version symbol: a foreign build
        assert ckernel.load("cider_pipeline.fuse._fusekernel", "no_such_symbol", 1, "CIDER_TEST_KERNEL") is None
    assert "does not load" in caplog.text and "no_such_symbol" in caplog.text
    assert ckernel.load("cider_pipeline.fuse._fusekernel", "cider_fusekernel_version", fusekernel.VERSION,
                        "CIDER_TEST_KERNEL") is not None
