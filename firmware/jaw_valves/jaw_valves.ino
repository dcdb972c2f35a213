// Jaw-valve board: Arduino Uno R4 (Minima or WiFi) switching the two 5/2-way solenoid valves of the
// dual-jaw gripper from line commands on USB serial. All protocol and watchdog logic is in
// jaw_protocol.h (host unit-tested); this file only wires it to pins, millis() and Serial.
// It must never block in loop(): the watchdog has to run even when the host has gone silent.
#include <Arduino.h>

#include "jaw_protocol.h"

// ---- Configuration (edit, then re-flash; the host reads safe state and timeout from the banner).
const uint8_t PIN_VALVE_LEFT = 2;    // to the driver (MOSFET / relay module) of the left-jaw valve
const uint8_t PIN_VALVE_RIGHT = 3;   // to the driver of the right-jaw valve
const uint8_t PIN_STATUS_LED = LED_BUILTIN;
const bool VALVE_ACTIVE_HIGH = true;  // false for active-low relay modules
const jaw::SafeState SAFE_STATE = jaw::SafeState::Hold;  // or jaw::SafeState::Open / ::Close
const uint32_t WATCHDOG_MS = 500;    // host silence that trips the watchdog
const unsigned long SERIAL_BAUD = 115200;  // never 1200: that rate resets the R4 to its bootloader

static jaw::Protocol protocol(jaw::Config{SAFE_STATE, WATCHDOG_MS});
static char reply[jaw::kReplyCap];

static void write_valves() {
  digitalWrite(PIN_VALVE_LEFT, protocol.left() == VALVE_ACTIVE_HIGH ? HIGH : LOW);
  digitalWrite(PIN_VALVE_RIGHT, protocol.right() == VALVE_ACTIVE_HIGH ? HIGH : LOW);
}

// LED: off before the first command, steady in RUN, blinking at 4 Hz once the watchdog tripped.
static void write_status_led(uint32_t now_ms) {
  const jaw::Mode mode = protocol.mode();
  const bool on = mode == jaw::Mode::Run || (mode == jaw::Mode::Safe && ((now_ms / 125u) & 1u));
  digitalWrite(PIN_STATUS_LED, on ? HIGH : LOW);
}

static void send(size_t n) {
  if (n == 0) return;
  // Drop a reply rather than wait for a host that stopped reading: loop() must keep running.
  // USB serial (Minima) reports its free room; the UART behind the WiFi board's bridge reports 0
  // ("unknown") and drains on its own, so only a known-too-small room skips the reply.
  const int room = Serial.availableForWrite();
  if (room > 0 && static_cast<size_t>(room) < n) return;
  Serial.write(reinterpret_cast<const uint8_t*>(reply), n);
}

void setup() {
  pinMode(PIN_VALVE_LEFT, OUTPUT);
  pinMode(PIN_VALVE_RIGHT, OUTPUT);
  pinMode(PIN_STATUS_LED, OUTPUT);
  write_valves();
  Serial.begin(SERIAL_BAUD);
  send(protocol.banner(reply, sizeof(reply)));  // lost if no host has the port open yet
}

void loop() {
  send(protocol.tick(millis(), reply, sizeof(reply)));
  while (Serial.available() > 0) {
    const int c = Serial.read();
    if (c < 0) break;
    send(protocol.on_byte(static_cast<char>(c), millis(), reply, sizeof(reply)));
    write_valves();  // apply each command as soon as it is parsed
  }
  write_valves();
  write_status_led(millis());
}
