# Two commands do all the set-up on a machine with python3 and pip:
#   make demo   install into .venv, make a phantom, run the whole pipeline on it
#   make test   install into .venv (with test extras) and run the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.bladder4d-installed

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU wheel of torch first (it lies on disk on our machines; elsewhere pip fetches it).
	# Without it, pip would resolve torch to a multi-GB CUDA build; any torch in range will do.
	$(PY) -m pip install -q torch==2.13.0 || echo "torch 2.13.0 not available; using the range"
	$(PY) -m pip install -q -e '.[test,batch]'
	touch $@

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/bladder4d phantom demo/seq.nii.gz --config configs/quick.toml -q
	$(VENV)/bin/bladder4d run demo/seq.nii.gz -o demo/out --truth demo/seq_truth.h5 --config configs/quick.toml
	$(VENV)/bin/bladder4d score demo/out/track.h5 demo/seq_truth.h5 -q
	@echo "results in demo/out: open demo/out/correlate/report.html"

test: $(STAMP)
	$(PY) -m pytest -q
	$(VENV)/bin/ruff check bladder4d tests scripts

.PHONY: install demo test
