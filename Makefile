PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip install --disable-pip-version-check -q -c constraints.txt
# the tests on both cores (pytest-xdist, work stealing: a long test at the end no longer leaves a core idle, 410 s ->
# 334 s here); `make test PYTEST_ARGS=` runs them in one process
PYTEST_ARGS ?= -n 2 --dist worksteal

.PHONY: train test lint bench clean mutation docs docs-serve tensorboard

$(VENV)/bin/activate:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q --upgrade pip

$(VENV)/.installed: $(VENV)/bin/activate pyproject.toml constraints.txt
	$(PIP) torch==2.13.0
	$(PIP) -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(PIP) -e '.[dev,docs,mujoco,ray,rl,myo]'
	touch $@

train: $(VENV)/.installed
	$(PY) -m train $(ARGS)

# the tests, then the docs site built strictly (a broken link or API reference fails `make test` too)
test: $(VENV)/.installed-dev
	$(PY) -m pytest $(PYTEST_ARGS)
	$(MAKE) --no-print-directory docs

# the documentation site (mkdocs-material + mkdocstrings) into site/; --strict: every warning is an error
docs: $(VENV)/.installed-dev
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

docs-serve: $(VENV)/.installed-dev
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve --strict

# TensorBoard over the runs (`make tensorboard LOGDIR=elsewhere`), at http://localhost:6006
LOGDIR ?= runs
tensorboard: $(VENV)/.installed
	$(VENV)/bin/tensorboard --logdir $(LOGDIR)

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check .

# Mutation testing of pitorch/ against the fast tests ([tool.mutmut] in pyproject.toml, docs/development.md). About 30 minutes on 2 cores, at the lowest CPU priority; not part of `make test` or CI.
# The results stay in mutants/ (git-ignored): `mutmut results`, `mutmut show NAME`.
$(VENV)/.installed-mutation: $(VENV)/.installed-dev
	$(PIP) -e '.[dev,mujoco,ray,myo,mutation]'
	touch $@

mutation: $(VENV)/.installed-mutation
	nice -n 19 $(VENV)/bin/mutmut run --max-children 2
	$(VENV)/bin/mutmut export-cicd-stats
	$(PY) -c "import json; s = json.load(open('mutants/mutmut-cicd-stats.json')); print(s)"

bench: $(VENV)/.installed
	$(PY) -m benchmarks $(ARGS)

clean:
	rm -rf $(VENV) build site *.egg-info
