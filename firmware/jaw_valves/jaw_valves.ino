// Jaw-valve board: Arduino Uno R4 (Minima or WiFi) switching the two 5/2-way solenoid valves of the
// dual-jaw gripper from line commands on USB serial. All protocol and watchdog logic is in
// jaw_protocol.h (host unit-tested); this file only wires it to pins, millis(), Serial and the
// MCU's hardware watchdog.
// It must never block in loop(): the protocol watchdog has to run even when the host has gone
// silent, and a pass that does not come back resets the MCU, which de-energises both valves.
#include <Arduino.h>
#include <WDT.h>

#include "jaw_protocol.h"

// ---- Configuration (edit, then re-flash; the host reads safe state and timeout from the banner).
const uint8_t PIN_VALVE_LEFT = 2;    // to the driver (MOSFET / relay module) of the left-jaw valve
const uint8_t PIN_VALVE_RIGHT = 3;   // to the driver of the right-jaw valve
const uint8_t PIN_STATUS_LED = LED_BUILTIN;
const bool VALVE_ACTIVE_HIGH = true;  // false for active-low relay modules
const jaw::SafeState SAFE_STATE = jaw::SafeState::Hold;  // or jaw::SafeState::Open / ::Close
const uint32_t WATCHDOG_MS = 500;    // host silence that trips the protocol watchdog
// A loop() pass longer than this resets the MCU. The WDT library rounds it up to a period the
// RA4M1 has: 150 ms gives 174.8 ms (16384 counts of PCLKB / 256). A healthy pass takes at most
// ~11 ms (two replies on the WiFi board's UART), so only a real hang trips it, and a hung board
// lets go of the valves well before a silent host would trip the protocol watchdog.
const uint32_t MCU_WATCHDOG_MS = 150;
// Minima: USB CDC ignores it. WiFi: the USB bridge runs its UART to this chip at whatever rate the
// host opened the port with, so the host must use this same rate.
const unsigned long SERIAL_BAUD = 115200;

static_assert(SERIAL_BAUD != 1200 && SERIAL_BAUD != 2400,
              "SERIAL_BAUD: a host opening the port at 1200 or 2400 baud resets an Uno R4 into a "
              "bootloader; use 115200");
static_assert(MCU_WATCHDOG_MS <= 5592,
              "MCU_WATCHDOG_MS: the RA4M1 watchdog cannot run longer than 5592 ms; lower it");
static_assert(MCU_WATCHDOG_MS < WATCHDOG_MS,
              "MCU_WATCHDOG_MS: keep it below WATCHDOG_MS, so a hung loop() ends sooner than the "
              "protocol watchdog would act");

// One loop() pass reads at most this many bytes and answers at most one line, so a host flooding
// the port cannot hold loop() long enough to trip the MCU watchdog; the rest waits a pass.
const size_t RX_BYTES_PER_PASS = 64;

#if defined(NO_USB)
// Uno R4 WiFi: the core maps Serial to the UART to the ESP32-S3 USB bridge. Its availableForWrite()
// is Print's default 0 ("unknown"), and its write() returns once the bytes are on the wire; that
// UART has no flow control, so a reply costs 10 bits a byte at SERIAL_BAUD (at most 5.5 ms at
// 115200) and never waits for the host. Bytes the host does not read are lost in the bridge.
static constexpr bool SERIAL_REPORTS_ROOM = false;
#else
// Uno R4 Minima: Serial is USB CDC. availableForWrite() is the free space in its 256-byte TX FIFO,
// and write() spins until all bytes are in it, which is forever once a host stops reading. So a
// reply that does not fit in the room reported (0 included: the FIFO is full) is dropped.
static constexpr bool SERIAL_REPORTS_ROOM = true;
#endif

#if !defined(NO_USB)
// Set by the core when a host asks for the bootloader over USB (dfu-util's detach, as an upload
// does): the core then counts on a watchdog reset to get there, so loop() stops refreshing ours.
// The core's own watchdog settings cannot take over once ours runs (the RA4M1 takes them once per
// reset), so without this the refreshes here would keep the board from rebooting and the upload
// would fail. Arduino's FreeRTOS port reads the same flag. The WiFi board's bridge resets by wire.
extern bool is_watchdog_reset_in_progress_for_upload;
static bool upload_reset_requested() { return is_watchdog_reset_in_progress_for_upload; }
#else
static bool upload_reset_requested() { return false; }
#endif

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

// Drops a reply rather than wait for a host that stopped reading: loop() must keep running.
static void send(size_t n) {
  if (n == 0) return;
  if (SERIAL_REPORTS_ROOM) {
    const int room = Serial.availableForWrite();
    if (room < 0 || static_cast<size_t>(room) < n) return;
  }
  Serial.write(reinterpret_cast<const uint8_t*>(reply), n);
}

void setup() {
  // The power-on state comes first, before anything that could stall: both valves de-energised
  // (the protocol starts with both outputs off, in BOOT). From reset until here the pins are
  // high-impedance inputs; pinMode(OUTPUT) on this core drives them LOW at once and write_valves()
  // sets the de-energised level microseconds later, far too soon for a relay or valve to move.
  pinMode(PIN_VALVE_LEFT, OUTPUT);
  pinMode(PIN_VALVE_RIGHT, OUTPUT);
  pinMode(PIN_STATUS_LED, OUTPUT);
  write_valves();
  write_status_led(0);
  // The MCU watchdog starts before the serial port, so a stall from here on resets the board.
  // begin() fails only for an out-of-range timeout (ruled out above) or a watchdog already started
  // (never on the Uno R4); the board would then run without it rather than not at all.
  WDT.begin(MCU_WATCHDOG_MS);
  Serial.begin(SERIAL_BAUD);
  send(protocol.banner(reply, sizeof(reply)));  // lost if no host has the port open yet
}

void loop() {
  // Once per pass: a pass that does not come back in time resets the MCU.
  if (!upload_reset_requested()) WDT.refresh();
  send(protocol.tick(millis(), reply, sizeof(reply)));
  for (size_t i = 0; i < RX_BYTES_PER_PASS && Serial.available() > 0; ++i) {
    const int c = Serial.read();
    if (c < 0) break;
    const size_t n = protocol.on_byte(static_cast<char>(c), millis(), reply, sizeof(reply));
    write_valves();  // apply each command as soon as it is parsed, before its reply goes out
    if (n > 0) {
      send(n);
      break;
    }
  }
  write_valves();
  write_status_led(millis());
}
