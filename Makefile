# make demo: set up .venv and run the main job.  make test: set up .venv and run the tests.
# make docs: docs/cli.md from the parser.
# make screenshot: docs/demo.png, the demo's recording in Rerun's web viewer (needs Chromium).
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export SDL_VIDEODRIVER := dummy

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
	$(PY) -m pytest tests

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
