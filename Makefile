# hdrcap: `make demo` and `make test` work on a fresh machine (Python 3.10+ with venv; nothing from apt).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo test test-fast bench bench-scaling bench-soak bench-peers clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,bench]'
	@rm -f $(VENV)/.installed-*
	@touch $@

demo: $(STAMP)
	$(VENV)/bin/hdrcap daemon --camera 'sim://?scene=window&seed=1&curve=filmic&shake=6' --out out --brackets 3 --frames 7 --interval 0 --save-frames

test: $(STAMP)
	$(PY) -m pytest -q

# The unit tests: no daemon runs, no real brackets, nothing marked slow (markers: pyproject.toml).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not daemon and not real_data and not browser"

# On demand, never in CI: speed against OpenCV in the same run (merge, align, preview, memory),
# calibration (OpenCV's Robertson alone takes minutes at 12 MP), tone mapping, radiance accuracy,
# split-halves agreement on the real brackets.
bench: $(STAMP)
	$(PY) bench/run.py
	$(PY) bench/bench_calib.py
	$(PY) bench/calib_accuracy.py
	$(PY) bench/bench_tonemap.py
	$(PY) bench/accuracy.py
	$(PY) bench/split_halves.py

# Time and peak memory against megapixels and frame count (writes bench/scaling.png).
bench-scaling: $(STAMP)
	$(PY) bench/scaling.py

# The daemon at 12 MP × 5 frames for two minutes: brackets/s, peak memory, drops, stage times.
bench-soak: $(STAMP)
	$(PY) bench/soak.py 120

# hdrcap against pfstools, Luminance HDR and OpenCV on the real brackets (odd against even frames); installs
# Debian's pfstools and luminance-hdr with apt-get when they are missing (docs/accuracy.md).
bench-peers: $(STAMP)
	$(PY) bench/peers.py

clean:
	rm -rf out .pytest_cache
