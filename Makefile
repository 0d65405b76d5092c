# fieldcal: the two commands a newcomer runs are `make demo` and `make test`.
# Both first install what is missing (Debian packages, the Python interop decoder).

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
CARGO ?= cargo
VENV := .venv
PY_PACKAGES := mcap-ros2-support==0.6.0 mcap==1.6.0
# Debian packages the build and the tests need (checked one by one, installed if missing).
APT_PACKAGES := build-essential pkg-config ca-certificates python3 python3-venv
DEMO := out/demo
BIN := target/debug/fieldcal

.PHONY: setup system-packages toolchain python-env build demo test bench clean

setup: system-packages toolchain python-env

system-packages:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

toolchain:
	@command -v $(CARGO) >/dev/null || { echo "cargo not found: install Rust (rustup, or Debian's cargo package)"; exit 1; }
	@command -v rustup >/dev/null && { rustup component list --installed 2>/dev/null | grep -q rustfmt || rustup component add rustfmt clippy; } || true

python-env: $(VENV)/.installed

$(VENV)/.installed: Makefile
	@python3 -m venv $(VENV)
	@$(VENV)/bin/pip install --quiet --disable-pip-version-check $(PY_PACKAGES)
	@touch $@

build: setup
	$(CARGO) build --workspace --all-targets

# Record a simulated laser-box trial and an odometry trial (each with hidden effects),
# inspect both, and analyse both blind.
demo: build
	@mkdir -p $(DEMO)
	$(BIN) record --source sim:datasets/scenarios/demo_laser_box.toml --speed 0 --out $(DEMO)/laser_box.mcap
	$(BIN) record --source sim:datasets/scenarios/demo_odometry_runs.toml --speed 0 --out $(DEMO)/odometry_runs.mcap
	$(BIN) inspect $(DEMO)/laser_box.mcap $(DEMO)/odometry_runs.mcap
	$(BIN) analyze $(DEMO)/laser_box.mcap $(DEMO)/odometry_runs.mcap --out $(DEMO)/analysis
	@echo; echo "demo recordings are in $(DEMO)/, tables and findings.json in $(DEMO)/analysis/ (try: $(BIN) analyze --json $(DEMO)/laser_box.mcap)"

test: build
	FIELDCAL_PYTHON=$(CURDIR)/$(VENV)/bin/python FIELDCAL_BIN=$(CURDIR)/$(BIN) $(CARGO) test --workspace

bench: build
	$(CARGO) run --release -p fieldcal -- bench record --seconds 60

clean:
	rm -rf target $(VENV) out
