# make demo: set up .venv and run the main job.  make test: set up .venv and run the tests
# (make test TEST_FLAGS="-k NAME" runs some of them in this process).
# make docs: docs/cli.md from the parser.
# make screenshot: docs/demo.png, the demo's recording in Rerun's web viewer (needs Chromium).
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export SDL_VIDEODRIVER := dummy
# The suite on every core (pytest-xdist; the Ray tests one after another on one worker), in a
# random order whose seed the first line prints (pytest-randomly: TEST_FLAGS+=--randomly-seed=N
# repeats an order), the 15 slowest tests and every skip with its reason.
TEST_FLAGS := -n auto --dist loadgroup --durations=15 -rs

.PHONY: demo test docs screenshot bench mutants pretrained lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/simloop demo --out runs/demo --overwrite

test: $(STAMP)
	$(PY) -m pytest tests $(TEST_FLAGS)

runs/demo/recording.rrd: | $(STAMP)
	@echo "no runs/demo/recording.rrd yet: running the demo first"
	$(VENV)/bin/simloop demo --out runs/demo --overwrite

docs: $(STAMP)
	$(PY) -m simloop.clidoc --write

screenshot: $(STAMP) runs/demo/recording.rrd
	$(PY) -m tests.simloop.browser runs/demo/recording.rrd docs/demo.png

bench: $(STAMP)
	for name in generate train gem divergence loop rerun accuracy faults scale; do $(PY) -m bench $$name --json; done

mutants: $(STAMP)
	$(PY) -m bench mutants

pretrained: $(STAMP)
	$(PY) -m simloop.demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs mutants
