"""The LED sketch's header tells the truth about the PWM frequency of each pin it drives."""

from __future__ import annotations

import re
from pathlib import Path

SKETCH = Path(__file__).resolve().parents[2] / "firmware" / "leds" / "leds.ino"
# analogWrite on a 16 MHz Uno (ATmega328P): Timer0 runs fast PWM at 16 MHz / 64 / 256, Timers 1
# and 2 phase-correct PWM at 16 MHz / 64 / 510.
UNO_PWM_HZ = {5: 977, 6: 977, 9: 490, 10: 490, 3: 490, 11: 490}


def test_the_header_gives_each_pins_own_pwm_frequency():
    text = SKETCH.read_text()
    pins = [int(p) for p in re.search(r"PINS\[CHANNELS\] = \{([^}]*)\}", text)[1].split(",")]
    header = text.split("#include")[0]
    assert "on these pins" not in header  # one frequency for all of them is not true on an Uno
    for channel, pin in enumerate(pins, 1):
        stated = re.search(rf"channel {channel}, D{pin}: Timer\d, about (\d+) Hz", header)
        assert stated, f"the header does not give D{pin}'s PWM frequency"
        assert abs(int(stated[1]) - UNO_PWM_HZ[pin]) / UNO_PWM_HZ[pin] < 0.01
