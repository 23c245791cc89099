# Quickstart: `make reproduce` (the laptop reproduction) and `make test`.
# Both create .venv from requirements.txt when it is missing or stale.
PY      := .venv/bin/python
PRESET  ?= quick
TABLE   ?= ours

.PHONY: reproduce smoke test test-fast bench clean-venv

.venv/stamp: requirements.txt
	python3 -m venv .venv
	.venv/bin/pip install --quiet -r requirements.txt
	sync    # the install's ~1 GB reach the disk here, not under the tests' fsyncs
	touch .venv/stamp

reproduce: .venv/stamp
	$(PY) reproduce.py --preset $(PRESET) --table $(TABLE)

smoke: .venv/stamp
	$(PY) reproduce.py --preset smoke --root runs/smoke --table both

test: .venv/stamp
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=10 tests

# the unit tests alone, without the two end-to-end pipelines (tests/test_smoke.py, tests/test_paper_preset.py)
test-fast: .venv/stamp
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=10 tests --ignore=tests/test_smoke.py --ignore=tests/test_paper_preset.py

bench: .venv/stamp
	$(PY) bench.py collect

clean-venv:
	rm -rf .venv
