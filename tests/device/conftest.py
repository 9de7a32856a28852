"""Fixtures for the device tests: configs, a recorder with mock pins, polling."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from gpiozero.pins.mock import MockFactory

from device.config import DeviceConfig, parse_config
from device.controls import Controls
from device.recorder import Recorder
from synth.waiting import wait_until

STREAMS = ("sync", "tactile_left", "tactile_right")


def poll(condition: Callable[[], object], timeout: float = 30.0, what: str = "condition") -> None:
    """Wait for `condition` (generous timeout: the CI machine is small and shared)."""
    wait_until(condition, what, timeout, every_s=0.02)


@pytest.fixture
def wait_for() -> Callable[..., None]:
    return poll


@pytest.fixture
def make_config(tmp_path: Path) -> Callable[..., DeviceConfig]:
    def make(**overrides) -> DeviceConfig:
        data = {
            "device_id": "test-pi",
            "data_dir": str(tmp_path / "data"),
            "start_session_at_boot": False,
            "cameras": [{"name": n, "source": "synthetic"} for n in STREAMS],
            "thresholds": {
                "long_press_s": 0.6,
                "debounce_s": 0.02,
                "free_space_floor": 0,
                "free_space_warn": 0,
                "reconnect_interval_s": 0.2,
            },
        }
        for key, value in overrides.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return parse_config(data)

    return make


class Rig:
    """A real recorder with real threads, its button and LED on gpiozero mock pins."""

    def __init__(self, config: DeviceConfig, **recorder_kwargs) -> None:
        self.config = config
        self.pins = MockFactory()
        self.recorder = Recorder(config, **recorder_kwargs)
        self.controls = Controls(config, pin_factory=self.pins)
        self.controls.attach(self.recorder)
        self.button = self.pins.pin(config.pins.button)
        self.led = self.pins.pin(config.pins.led)

    def press(self, hold_s: float = 0.12) -> None:
        self.button.drive_low()
        time.sleep(hold_s)
        self.button.drive_high()
        time.sleep(self.config.thresholds.debounce_s * 3)

    def long_press(self) -> None:
        self.press(self.config.thresholds.long_press_s + 0.4)

    def frames(self, stream: str) -> int:
        session = self.recorder.session
        if session is None:
            return 0
        return next(c.frames for c in session.counters if c.name == stream)

    def close(self) -> None:
        self.recorder.shutdown()
        self.controls.close()


@pytest.fixture
def rig_factory() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(config: DeviceConfig, **kwargs) -> Rig:
        rig = Rig(config, **kwargs)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()
