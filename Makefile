# facerecon: the two Quick-start commands are `make demo` and `make test` (see README.md).
# Both set everything up first: the Debian packages for headless rendering (installed when run as root,
# otherwise named), then a virtual environment in .venv with facerecon installed editable (the tests run against
# the source tree being edited), and the package as users get it (non-editable) in build/installed: import-linter
# reads the layers from it, and `make test` runs the installed-package tests against it too.

# A Python >= 3.11 that every user can run: the system's (Debian's /usr/bin/python3) before one in a private
# home (a pyenv under /root is mode 0700, and a venv made from it runs for root only).
PYTHON ?= $(shell for p in /usr/bin/python3 /usr/local/bin/python3 python3; do \
  if $$p -c 'import sys; assert sys.version_info >= (3, 11)' 2>/dev/null; then echo $$p; break; fi; done)
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out/demo
APT_PACKAGES := python3-venv libglib2.0-0 libegl1 libgl1 libx11-6 libdbus-1-3 libfontconfig1 libfreetype6 \
  fonts-dejavu-core libxkbcommon0 xvfb xauth libxcb-cursor0 libxcb-icccm4 libxcb-image0 libxcb-keysyms1 \
  libxcb-render-util0 libxcb-render0 libxcb-shape0 libxcb-util1 libxcb-xkb1 libxkbcommon-x11-0

INSTALLED := build/installed

.PHONY: setup system-packages venv installed demo test lint bench clean

setup: system-packages venv

system-packages:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q 'ok installed' || echo $$p; done); \
	if [ -z "$$missing" ]; then echo "system packages: all present"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing system packages: $$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	else echo "missing system packages; run as root: apt-get install -y --no-install-recommends $$missing"; exit 1; fi

$(BIN)/python:
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "facerecon needs Python >= 3.11"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

venv: $(BIN)/python
	rm -rf $(VENV)/lib/python3*/site-packages/facerecon  # a non-editable copy from an older checkout
	$(BIN)/python -m pip install -q -e ".[test,compressed]"
	$(BIN)/python -m facerecon.fitting._bvh

installed: venv
	rm -rf $(INSTALLED)
	$(BIN)/python -m pip install -q --no-deps --target $(INSTALLED) .
	PYTHONPATH=$(INSTALLED) $(BIN)/python -m facerecon.fitting._bvh

demo: setup
	$(BIN)/facerecon demo --out $(OUT)

lint: setup installed
	$(BIN)/ruff check app volume fitting tests
	PYTHONPATH=$(INSTALLED) $(BIN)/lint-imports

test: setup lint
	QT_API=pyqt6 $(BIN)/python -m pytest -n auto --dist loadfile -m "not alone"
	QT_API=pyqt6 $(BIN)/python -m pytest -m alone
	QT_API=pyqt6 PYTHONPATH=$(INSTALLED) $(BIN)/python -m pytest -p no:cacheprovider -m installed

bench: setup
	$(BIN)/facerecon bench --json out/bench.json

clean:
	rm -rf $(VENV) out build *.egg-info
