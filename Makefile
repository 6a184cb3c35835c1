# Two commands a newcomer needs (see README):  make demo   and   make test
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
CIDER  := $(VENV)/bin/cider
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
EXAMPLE := examples/templeSparseRing/images

.PHONY: install demo test test-fast clean

# libusb-1.0 is the system library open3d needs; torch 2.13.0 is the CPU build (a bare
# `torch` requirement would pull a multi-GB CUDA build).  setup.py builds the optional compiled
# kernels (with the C compiler where there is one; numpy / torch code runs otherwise).
$(VENV)/.installed: pyproject.toml setup.py cider_pipeline/fuse/_fusekernel.c cider_pipeline/model/engine/_agckernel.c
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  echo "installing the system library libusb-1.0 (needed by open3d)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0; fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,cluster]'
	@touch $@

install: $(VENV)/.installed

demo: install
	$(CIDER) reconstruct $(EXAMPLE) out/templeSparseRing

test: install
	$(PY) -m pytest -q tests

test-fast: install
	$(PY) -m pytest -q -m "not slow" tests

clean:
	rm -rf $(VENV) out
