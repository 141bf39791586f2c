# The two commands a new user runs: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install test test-fast demo bench browser-deps clean

install: $(STAMP)

# Re-install only when the project's dependency list changes.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# opencv-contrib replaces opencv-python-headless (both own cv2/): never keep the two side by side.
	-$(PY) -m pip uninstall -q -y opencv-python-headless 2>/dev/null
	$(PY) -m pip install -q --no-compile -e '.[test]'
	@# byte-code on every core (pip compiles one file at a time); as pip's own, it skips a file that
	@# does not compile (torch ships a test helper in Python 3.12 syntax), so its status is not the install's
	$(PY) -m compileall -q -j 0 $(VENV)/lib >/dev/null || true
	touch $(STAMP)

# Debian's Chromium for the real-browser tests (Playwright cannot download its own here) and
# strace, which watches the durable-write order (fsync, rename, folder fsync) in the tests.
browser-deps:
	@{ command -v chromium >/dev/null 2>&1 && command -v strace >/dev/null 2>&1; } || { \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium strace >/dev/null) \
	  || { echo "make browser-deps: could not install Debian's chromium and strace; their tests will be skipped (under CI=true: fail)" >&2; \
	       test "$$CI" != true; }; }

test: install browser-deps
	OMP_NUM_THREADS=2 $(PY) -m pytest -q --durations=15

test-fast: install
	$(PY) -m pytest -q -m 'not slow and not browser'

demo: install
	$(VENV)/bin/groundviz demo

bench: install
	$(PY) -m benchmarks.run

clean:
	rm -rf $(VENV) build *.egg-info
