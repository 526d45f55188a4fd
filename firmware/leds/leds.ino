// labflow LED relay board: an Arduino (Uno/Nano class) switching the probe's LEDs through
// solid-state relays. It speaks the line protocol of labflow's `led-board` driver, the same
// one the simulator's LED board speaks (docs/simulator.md, docs/instruments.md):
//
//   ID?                 -> ID LABFLOW-LEDS 1.0 CHANNELS 4
//   ON <ch|ALL>         -> OK
//   OFF <ch|ALL>        -> OK
//   LEVEL <ch|ALL> <n>  -> OK            n = 0..255, the PWM duty used while on (boot: 255)
//   STATE?              -> STATE 1:ON:255 2:OFF:255 3:OFF:255 4:OFF:255
//   errors              -> ERR 1 UNKNOWN COMMAND | ERR 2 BAD CHANNEL | ERR 3 BAD LEVEL
//                          | ERR 4 LINE TOO LONG
//
// Lines end in '\n' ('\r' is ignored), at most 63 characters, case-insensitive; one answer
// line per command. At boot every relay is open (LEDs off) and the board prints
// "READY LABFLOW-LEDS 1.0".
//
// Wiring: each SSR's control input on a PWM pin (below) through its series resistor, SSR
// minus to GND. Use DC-output SSRs rated for the LED supply. A duty below 255 drives the SSR
// with the pin's PWM, whose frequency on an Uno (16 MHz ATmega328P) depends on the timer:
//   channel 1, D3: Timer2, about 490 Hz (a 2.04 ms period)
//   channel 2, D5: Timer0, about 980 Hz (a 1.02 ms period; Timer0 also runs millis())
//   channel 3, D6: Timer0, about 980 Hz (1.02 ms)
//   channel 4, D9: Timer1, about 490 Hz (2.04 ms)
// An SSR follows a pulse only if its turn-on plus turn-off time is small against the pulse:
// at duty n the pulse lasts n/255 of the period, so channels 2 and 3 need an SSR twice as
// fast as channels 1 and 4 do for the same level. Check the SSR's datasheet times against the
// shortest pulse you use (e.g. 10 % duty: 0.1 ms on D5/D6, 0.2 ms on D3/D9), dim on channels
// 1 and 4 where it is tight, or keep levels at 255 and dim with the LED driver instead.

#include <Arduino.h>
#include <ctype.h>
#include <stdlib.h>
#include <string.h>

const uint8_t CHANNELS = 4;
const uint8_t PINS[CHANNELS] = {3, 5, 6, 9};  // PWM-capable on ATmega328P boards
const uint8_t MAX_LINE = 63;
const long BAUD = 115200;

bool on[CHANNELS];
uint8_t level[CHANNELS];
char line[MAX_LINE + 1];
uint8_t used = 0;
bool overflow = false;

void apply(uint8_t ch) {
  uint8_t duty = on[ch] ? level[ch] : 0;
  if (duty == 0) {
    digitalWrite(PINS[ch], LOW);
  } else if (duty == 255) {
    digitalWrite(PINS[ch], HIGH);
  } else {
    analogWrite(PINS[ch], duty);
  }
}

// "ALL" -> -1, "1".."CHANNELS" -> 0-based index, anything else -> -2.
int channelOf(const char *word) {
  if (strcmp(word, "ALL") == 0) return -1;
  char *end;
  long ch = strtol(word, &end, 10);
  if (*word == '\0' || *end != '\0' || ch < 1 || ch > CHANNELS) return -2;
  return (int)(ch - 1);
}

void printState() {
  Serial.print("STATE");
  for (uint8_t i = 0; i < CHANNELS; i++) {
    Serial.print(' ');
    Serial.print(i + 1);
    Serial.print(on[i] ? ":ON:" : ":OFF:");
    Serial.print(level[i]);
  }
  Serial.print('\n');
}

void reply(const char *text) {
  Serial.print(text);
  Serial.print('\n');
}

void handle(char *text) {
  for (char *p = text; *p; p++) *p = toupper(*p);
  char *words[4];
  uint8_t n = 0;
  for (char *w = strtok(text, " \t"); w && n < 4; w = strtok(NULL, " \t")) words[n++] = w;
  if (n == 0) return;  // blank lines get no answer
  if (n == 1 && strcmp(words[0], "ID?") == 0) {
    Serial.print("ID LABFLOW-LEDS 1.0 CHANNELS ");
    Serial.print(CHANNELS);
    Serial.print('\n');
    return;
  }
  if (n == 1 && strcmp(words[0], "STATE?") == 0) {
    printState();
    return;
  }
  bool isOn = strcmp(words[0], "ON") == 0;
  bool isOff = strcmp(words[0], "OFF") == 0;
  bool isLevel = strcmp(words[0], "LEVEL") == 0;
  if (!((isOn || isOff) && n == 2) && !(isLevel && n == 3)) {
    reply("ERR 1 UNKNOWN COMMAND");
    return;
  }
  int ch = channelOf(words[1]);
  if (ch == -2) {
    reply("ERR 2 BAD CHANNEL");
    return;
  }
  long duty = 0;
  if (isLevel) {
    char *end;
    duty = strtol(words[2], &end, 10);
    if (*end != '\0' || !isdigit(words[2][0]) || duty < 0 || duty > 255) {
      reply("ERR 3 BAD LEVEL");
      return;
    }
  }
  for (uint8_t i = 0; i < CHANNELS; i++) {
    if (ch != -1 && i != ch) continue;
    if (isLevel) {
      level[i] = (uint8_t)duty;
    } else {
      on[i] = isOn;
    }
    apply(i);
  }
  reply("OK");
}

void setup() {
  for (uint8_t i = 0; i < CHANNELS; i++) {
    on[i] = false;
    level[i] = 255;
    pinMode(PINS[i], OUTPUT);
    apply(i);
  }
  Serial.begin(BAUD);
  reply("READY LABFLOW-LEDS 1.0");
}

void loop() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\r') continue;
    if (c != '\n') {
      if (used < MAX_LINE) {
        line[used++] = c;
      } else {
        overflow = true;  // keep reading to the end of the line, then refuse it
      }
      continue;
    }
    line[used] = '\0';
    if (overflow) {
      reply("ERR 4 LINE TOO LONG");
    } else {
      handle(line);
    }
    used = 0;
    overflow = false;
  }
}
