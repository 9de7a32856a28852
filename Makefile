# Every target sets up .venv itself: `make demo` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test demo serve bench lint device-install browser clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[device,server,train,dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Debian's Chromium for the browser tests. Without root or apt the install is skipped with
# a warning and the browser tests skip with a reason (under CI=true they fail instead).
browser:
	@command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium) \
		|| echo "warning: could not install chromium; the browser tests will skip"

test: $(STAMP) browser
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/python scripts/demo.py

serve: $(STAMP)
	$(BIN)/vitamin-server serve

bench: $(STAMP)
	$(BIN)/python -m bench

# Sets up a Raspberry Pi (run there as root; never from tests): a venv that sees the
# system's picamera2 and lgpio, the config (written from the attached cameras if absent),
# the recorder unit (and the uploader's, when present) installed and enabled.
DEVICE_PREFIX ?= /opt/vitamin
device-install:
	@test "$$(id -u)" = 0 || { echo "run as root: sudo make device-install"; exit 1; }
	apt-get install -y -qq python3-venv python3-picamera2 python3-lgpio v4l-utils
	python3 -m venv --system-site-packages $(DEVICE_PREFIX)/venv
	$(DEVICE_PREFIX)/venv/bin/python -m pip install --quiet '.[device]'
	install -d $(DEVICE_PREFIX)/docs && install -m 0644 docs/hardware.md $(DEVICE_PREFIX)/docs/
	id vitamin >/dev/null 2>&1 || useradd --system --home-dir /var/lib/vitamin --groups video,gpio vitamin
	install -d -m 0755 /etc/vitamin
	test -e /etc/vitamin/device.toml || \
		$(DEVICE_PREFIX)/venv/bin/vitamin-device cameras --write-config /etc/vitamin/device.toml
	chgrp vitamin /etc/vitamin/device.toml && chmod 0640 /etc/vitamin/device.toml  # holds the token
	for unit in vitamin-recorder vitamin-uploader; do \
		test -f systemd/$$unit.service || continue; \
		sed 's|/opt/vitamin|$(DEVICE_PREFIX)|g' systemd/$$unit.service > /etc/systemd/system/$$unit.service; \
		systemctl daemon-reload; systemctl enable --now $$unit.service; \
	done

clean:
	rm -rf $(VENV) demo-output .pytest_cache
