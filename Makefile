# The two commands a new machine needs: `make demo` (the in-process line) and `make test`.
# Both create the virtual environment in .venv first (Python 3.11+, packages from PyPI). `make test-faults`
# runs the fault-injection suite on the multi-process line (root for its tmpfs mounts); CI runs it after `make test`,
# then `make test-soak`: 16 stations under random faults from a seeded schedule, at most 10 minutes.
# The development environment installs from constraints.txt: every package pinned, the linters and the type
# checker included, so a new release cannot change a verdict on code nobody changed. `make lock` upgrades
# the pins on purpose (commit constraints.txt on its own); `make test-latest` proves the newest releases
# that pyproject.toml's ranges allow, the ones a user's fresh install gets.
SHELL := bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
LATEST ?= .venv-latest
PIP := pip install --quiet --disable-pip-version-check

.PHONY: demo test test-quick test-statistics test-browser test-faults test-soak test-honesty test-latest lint lock bench clean

# The suite on three xdist workers on two cores: many of its tests spend their time waiting on a line that runs in
# real time, so a third worker fills the cores those waits leave idle (measured: 4:48 against 5:40 on two, slower
# again on four). The tests that drive a line in real time (the process tier) share one worker, one after another
# (--dist loadgroup), so that they do not stretch each other's segments. The unit tier alone (test-quick) is all
# computation: two workers, one a core.
XDIST := -n 3 --dist loadgroup
XDIST_QUICK := -n 2 --dist loadgroup

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/$(PIP) --constraint constraints.txt -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/linecal demo

# Every tier but the slow suites below: the browser, the faults, the soak, the honesty suite and the statistics.
SUITE := not browser and not faults and not soak and not honesty and not statistics

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q $(XDIST) -m "$(SUITE)"

# The unit tier alone: no bus, no other process, and not its statistics: under a minute.
test-quick: $(VENV)/.installed
	$(BIN)/python -m pytest -q $(XDIST_QUICK) -m "unit and not statistics and not honesty"

# The statistics: thousands of fits on data of a known answer against their stated uncertainty (the
# Monte-Carlo checks, each shipped routine's predicted against its fitted spread) and the routines designed from
# scratch; in the unit tier, but minutes of fitting: CI runs them after make test.
test-statistics: $(VENV)/.installed
	$(BIN)/python -m pytest -q $(XDIST_QUICK) -m "statistics"

# The console in a real browser: Playwright drives Debian's chromium (/usr/bin/chromium, apt-get install chromium).
test-browser: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m browser tests/console

# The fault-injection suite: the multi-process line under kills, bad disks, malformed and forged messages.
test-faults: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m faults tests/faults
	$(BIN)/python -m tests.faults.table

# The chaos soak: 16 simulated stations under faults at random times from a seeded schedule (LINECAL_SOAK_SEED),
# bounded at 10 minutes (an interrupt lets the test stop every process it started); its table is printed
# whether it passed or not.
test-soak: $(VENV)/.installed
	timeout --signal=INT --kill-after=60 600 $(BIN)/python -m pytest -q -m soak tests/soak; status=$$?; \
	  $(BIN)/python -m tests.soak.table; exit $$status

# Honest uncertainty: every record against the simulator's truth on 352 units drawn through the in-process
# line (a few minutes); the table of the session is printed whether the tests passed or not.
test-honesty: $(VENV)/.installed
	$(BIN)/python -m pytest -q -m honesty tests/honesty; status=$$?; \
	  $(BIN)/python -m tests.honesty.table --last; exit $$status

# What a virtual environment holds, as constraints.txt pins it (linecal itself and pip's own tools left out).
freeze = $(1)/bin/pip list --disable-pip-version-check --format=freeze \
	| grep -v -e '^linecal=' -e '^pip=' -e '^setuptools=' | sort -f

# The newest releases pyproject.toml's ranges allow, in a fresh virtual environment without constraints.
$(LATEST)/.installed: pyproject.toml
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/$(PIP) --upgrade -e '.[dev]'
	touch $@

# The suite and its statistics on those newest releases, the ones a user's fresh install gets; it names what
# differs from the pins.
test-latest:
	rm -f $(LATEST)/.installed
	$(MAKE) $(LATEST)/.installed
	$(call freeze,$(LATEST)) | diff <(grep -v '^#' constraints.txt) - | grep '^[<>]' \
	  || echo "the newest releases in range are the pinned ones"
	$(LATEST)/bin/python -m pytest -q $(XDIST) -m "not browser and not faults and not soak and not honesty"

# Pins the newest releases in range into constraints.txt; then `make test test-latest lint`, and commit it alone.
lock:
	rm -f $(LATEST)/.installed
	$(MAKE) $(LATEST)/.installed
	{ echo "# Every package of the development environment, pinned; regenerate with \`make lock\`."; \
	  $(call freeze,$(LATEST)); } > constraints.txt

lint: $(VENV)/.installed
	$(BIN)/ruff check .
	$(BIN)/mypy linecal shared services stations

bench: $(VENV)/.installed
	$(BIN)/python bench/fits.py

clean:
	rm -rf $(VENV) $(LATEST) build *.egg-info
