"""`vitamin-device record`: the recorder as a systemd service (Type=notify, watchdog).

Logs one line per event to stderr (journald adds the time). SIGTERM/SIGINT end the
session cleanly; SIGUSR1 acts as a short press and SIGUSR2 as a long press (for remote
use: `systemctl kill -s USR1 vitamin-recorder`).
"""

from __future__ import annotations

import logging
import signal
import sys
import threading

import sdnotify
from gpiozero.exc import GPIOZeroError

from device.config import DeviceConfig
from device.controls import Controls
from device.recorder import Recorder

log = logging.getLogger("vitamin.daemon")

WATCHDOG_PING_S = 2.0  # the unit's WatchdogSec is 30 s


def setup_logging() -> None:
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )


def _controls(config: DeviceConfig) -> Controls | None:
    try:
        return Controls(config)
    except GPIOZeroError as exc:
        log.error("no GPIO (%s): running without button and LED", exc)
        return None


def _summary(recorder: Recorder) -> str:
    status = recorder.status()
    streams = " ".join(f"{s.name}={s.fps:.0f}fps/{s.drops}drops" for s in status.streams)
    episode = f" episode {status.episode}" if status.episode is not None else ""
    return f"{status.state}{episode} {status.session_id or ''} {streams}".strip()


def run_recorder_daemon(config: DeviceConfig) -> int:
    setup_logging()
    recorder = Recorder(config)
    controls = _controls(config)
    if controls is not None:
        controls.attach(recorder)
    notifier = sdnotify.SystemdNotifier()
    stop = threading.Event()
    reason = ["shutdown"]

    def on_stop(signum: int, _frame: object) -> None:
        reason[0] = signal.Signals(signum).name.lower()
        stop.set()

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGUSR1, lambda *_: recorder.press_short())
    signal.signal(signal.SIGUSR2, lambda *_: recorder.press_long())
    try:
        recorder.start()
    except OSError as exc:
        log.error("cannot use the data folder %s: %s", config.data_dir, exc)
        return 1
    notifier.notify("READY=1")
    log.info("recorder ready (data in %s)", config.data_dir)
    try:
        while not stop.wait(WATCHDOG_PING_S):
            if recorder.healthy():
                notifier.notify("WATCHDOG=1")
            else:
                log.error("recorder unhealthy: withholding the watchdog ping")
            notifier.notify(f"STATUS={_summary(recorder)}")
    finally:
        notifier.notify("STOPPING=1")
        log.info("stopping (%s)", reason[0])
        recorder.shutdown(reason[0])
        if controls is not None:
            controls.close()
    return 0
