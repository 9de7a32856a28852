"""The button (debounced in our code) and the LED patterns, on gpiozero mock pins."""

from __future__ import annotations

import threading
import time

from gpiozero import Button
from gpiozero.pins.mock import MockFactory

from device.controls import Feedback, Pattern, PressDetector, pattern_for
from device.recorder import RecorderState


def _detector(long_press_s=0.5, debounce_s=0.03):
    pins = MockFactory()
    button = Button(17, pull_up=True, bounce_time=None, pin_factory=pins)
    presses: list[tuple[str, int]] = []
    got = threading.Event()

    def record(kind):
        def on(t):
            presses.append((kind, t))
            got.set()

        return on

    PressDetector(
        button,
        long_press_s=long_press_s,
        debounce_s=debounce_s,
        on_short=record("short"),
        on_long=record("long"),
    )
    return pins.pin(17), presses, got


def test_bouncing_contact_counts_as_one_short_press(wait_for):
    pin, presses, _ = _detector()
    t_before = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    pin.drive_low()
    t_first_edge = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    pin.drive_high()
    for _ in range(5):  # contact bounce: edges 2 ms apart
        pin.drive_low()
        time.sleep(0.002)
        pin.drive_high()
        time.sleep(0.002)
    pin.drive_low()
    time.sleep(0.15)
    for _ in range(3):
        pin.drive_high()
        time.sleep(0.002)
        pin.drive_low()
        time.sleep(0.002)
    pin.drive_high()
    wait_for(lambda: presses, what="a press")
    time.sleep(0.2)
    assert [k for k, _ in presses] == ["short"]
    # the press time is the first edge of the burst, not the moment it settled
    assert t_before <= presses[0][1] <= t_first_edge


def test_glitch_shorter_than_debounce_is_ignored():
    pin, presses, _ = _detector(debounce_s=0.2)
    pin.drive_low()
    time.sleep(0.005)
    pin.drive_high()
    time.sleep(0.5)
    assert presses == []


def test_long_press_fires_while_held_and_no_short_on_release(wait_for):
    pin, presses, got = _detector(long_press_s=0.4)
    pin.drive_low()
    assert got.wait(5), "no long press while held"
    assert [k for k, _ in presses] == ["long"]
    pin.drive_high()
    time.sleep(0.2)
    assert [k for k, _ in presses] == ["long"]


def test_patterns_differ_per_state_and_drive_the_led(wait_for):
    patterns = {pattern_for(s, low) for s in RecorderState for low in (False, True)}
    assert {
        Pattern.IDLE,
        Pattern.SESSION,
        Pattern.RECORDING,
        Pattern.DISK_LOW,
        Pattern.DISK_LOW_RECORDING,
        Pattern.DISK_FULL,
        Pattern.ERROR,
    } == patterns
    assert len({p.value for p in Pattern}) == len(Pattern)
    pins = MockFactory()
    feedback = Feedback(27, pin_factory=pins)
    led = pins.pin(27)
    feedback.on_state(RecorderState.EPISODE, False)
    assert led.state is True  # solid on
    feedback.on_state(RecorderState.ERROR, False)  # "10" at 100 ms: fast blink
    start = len(led.states)
    wait_for(lambda: len(led.states) - start >= 6, what="blinking")
    changes = led.states[start:]
    gaps = [s.timestamp for s in changes[1:]]  # MockPin stores the time since the last change
    assert all(0.05 < g < 1.0 for g in gaps)
    assert {s.state for s in changes} == {True, False}
    feedback.close()


def test_buzzer_beeps_on_episode_start_and_stop(wait_for):
    pins = MockFactory()
    feedback = Feedback(27, buzzer_pin=22, pin_factory=pins)
    buzzer = pins.pin(22)
    feedback.on_state(RecorderState.SESSION, False)
    assert not any(s.state for s in buzzer.states)  # no beep for the first state
    feedback.on_state(RecorderState.EPISODE, False)
    wait_for(lambda: [s.state for s in buzzer.states].count(True) == 1, what="one beep")
    wait_for(lambda: buzzer.state is False, what="the beep to end")
    feedback.on_state(RecorderState.SESSION, False)
    wait_for(lambda: [s.state for s in buzzer.states].count(True) == 3, what="two more beeps")
    feedback.close()
