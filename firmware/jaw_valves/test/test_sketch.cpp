// Runs the real sketch (jaw_valves.ino) on the host under arduino_shim, built once per board: as is
// for the Uno R4 Minima (Serial = USB CDC) and with -DNO_USB for the Uno R4 WiFi (Serial = the UART
// to its USB bridge). Checks that commands reach the valve pins, the protocol watchdog applies the
// safe state, a reply never holds loop() up, and the MCU watchdog resets a hung loop() into the
// de-energised power-on state but never trips on a healthy one.
// Build: g++ -std=c++17 -I arduino_shim test_sketch.cpp [-DNO_USB]
#include <Arduino.h>
#include <WDT.h>

#include <cstring>
#include <string>

#include "../jaw_valves.ino"  // the sketch itself, pins and configuration included
#include "mini_test.h"

namespace {

constexpr uint64_t kMs = 1000000;  // ns

#ifdef NO_USB
const char* const kBoard = "test_sketch (Uno R4 WiFi, UART)";
#else
const char* const kBoard = "test_sketch (Uno R4 Minima, USB CDC)";
#endif

// Wire time of n bytes at SERIAL_BAUD on the WiFi board's UART (8N1: 10 bits a byte).
uint64_t wire_ns(size_t n) { return (n * 10u * 1000000000u + SERIAL_BAUD - 1) / SERIAL_BAUD; }

// The sketch's statics as the board's startup code leaves them after a reset.
void reinit_sketch_statics() {
  protocol = jaw::Protocol(jaw::Config{SAFE_STATE, WATCHDOG_MS});
  std::memset(reply, 0, sizeof(reply));
}

struct Pass {
  std::string tx;
  uint64_t took_ns;
  bool hung;
};

// One loop() pass at board time at_ms (if later than now); what it wrote and how long it took.
Pass pass_at(uint64_t at_ms) {
  shim::at_ms(at_ms);
  Serial.tx.clear();
  const uint64_t t0 = shim::now_ns;
  bool hung = false;
  try {
    shim::step();
  } catch (const shim::Hung& e) {
    std::fprintf(stderr, "  %s\n", e.what());
    hung = true;
  }
  return {Serial.tx, shim::now_ns - t0, hung};
}

std::string host_send(const std::string& line, uint64_t at_ms) {
  shim::at_ms(at_ms);
  for (char c : line + "\n") Serial.rx.push_back(c);
  return pass_at(at_ms).tx;
}

// Passes every 10 ms of board time up to at_ms; after a reset, board time starts again from 0
// (at most 1000 passes, so a board that keeps resetting fails the test instead of hanging it).
std::string run_until(uint64_t at_ms) {
  std::string out;
  int passes = 0;
  for (uint64_t t = millis(); t <= at_ms && passes < 1000; t = millis() + 10, ++passes) {
    out += pass_at(t).tx;
  }
  CHECK(passes < 1000);
  return out;
}

bool valves_driven(int left, int right) {
  return shim::pin_mode[PIN_VALVE_LEFT] == OUTPUT && shim::pin_mode[PIN_VALVE_RIGHT] == OUTPUT &&
         shim::pin_level[PIN_VALVE_LEFT] == left && shim::pin_level[PIN_VALVE_RIGHT] == right;
}

size_t count(const std::string& text, const std::string& what) {
  size_t n = 0;
  for (size_t i = text.find(what); i != std::string::npos; i = text.find(what, i + 1)) ++n;
  return n;
}

// The stand-in WDT against the real library's arithmetic (PCLKB 24 MHz), and its reset timing.
void test_watchdog_stand_in() {
  shim::power_up();
  shim::wdt = shim::Watchdog{};
  CHECK(WDT.begin(5593) == 0);  // above 16384 x 8192 / 24 MHz
  CHECK(!shim::wdt.running);
  CHECK(WDT.begin(5592) == 1 && WDT.getTimeout() == 5592);
  CHECK(WDT.begin(100) == 1 && WDT.getTimeout() == 5592);  // a second begin() changes nothing
  const uint32_t asked[] = {40, 60, 150, 174, 175, 250, 500};
  const uint32_t got[] = {43, 87, 174, 174, 349, 349, 699};
  for (size_t i = 0; i < sizeof(asked) / sizeof(asked[0]); ++i) {
    shim::wdt = shim::Watchdog{};
    CHECK(WDT.begin(asked[i]) == 1);
    CHECK(WDT.getTimeout() == got[i]);
  }

  // A pass every 170 ms keeps the sketch's watchdog (174.76 ms) fed; one 180 ms late resets.
  shim::power_up();
  for (int i = 1; i <= 10; ++i) pass_at(170u * i);
  CHECK(shim::resets == 0);
  pass_at(1700 + 180);
  CHECK(shim::resets == 1);
  CHECK(shim::last_reset_ns == 1700 * kMs + 174762667);
}

void test_commands_and_protocol_watchdog() {
  shim::power_up();
  CHECK(Serial.baud() == 115200);
  CHECK(valves_driven(LOW, LOW));
  CHECK_EQ(Serial.tx, "JAWS fw=1.0.0 proto=1 safe=HOLD wd_ms=500\n");

  CHECK_EQ(host_send("J 1 0 1", 100), "OK 1 0 1\n");
  CHECK(valves_driven(HIGH, LOW));
  CHECK(shim::pin_level[LED_BUILTIN] == HIGH);  // RUN
  CHECK_EQ(host_send("J 1 1 2", 200), "OK 1 1 2\n");
  CHECK(valves_driven(HIGH, HIGH));

  // The host falls silent: the watchdog trips once and HOLD keeps both valves energised.
  CHECK_EQ(run_until(1000), "WD 1 1 1\n");
  CHECK(valves_driven(HIGH, HIGH));
  CHECK_EQ(host_send("H 3", 1010), "HB 3 1 1 SAFE 1\n");
  CHECK_EQ(host_send("J 0 0 4", 1100), "OK 0 0 4\n");
  CHECK_EQ(host_send("S", 1110), "ST 0 0 RUN 1 1110\n");
  CHECK(shim::resets == 0);  // the protocol watchdog is not the MCU's
}

#ifndef NO_USB
// Minima: a reply that does not fit in the room USB CDC reports is dropped, never waited for.
void test_usb_reply_dropped_when_room_too_small() {
  shim::power_up();
  Serial.host_reading = false;  // the host stopped reading: the TX FIFO fills and stays full
  Serial.room = 4;
  Serial.rx.insert(Serial.rx.end(), {'J', ' ', '1', ' ', '0', ' ', '4', '\n'});
  Pass p = pass_at(100);
  CHECK(!p.hung);
  CHECK_EQ(p.tx, "");
  CHECK(valves_driven(HIGH, LOW));  // the command still applies

  Serial.room = 0;  // full: 0 means no room on USB CDC, not "unknown"
  Serial.rx.insert(Serial.rx.end(), {'J', ' ', '0', ' ', '0', ' ', '5', '\n'});
  p = pass_at(110);
  CHECK(!p.hung);
  CHECK(p.took_ns == 0);
  CHECK_EQ(p.tx, "");
  CHECK(valves_driven(LOW, LOW));
  CHECK(shim::resets == 0);

  Serial.room = 9;  // exactly "OK 1 1 6\n": sent
  Serial.rx.insert(Serial.rx.end(), {'J', ' ', '1', ' ', '1', ' ', '6', '\n'});
  CHECK_EQ(pass_at(120).tx, "OK 1 1 6\n");
  CHECK(Serial.room == 0);
  Serial.host_reading = true;
  Serial.room = shim::kUsbTxFifo;
  CHECK_EQ(host_send("S", 130), "ST 1 1 RUN 0 130\n");
}

// Minima: an upload's request for the bootloader (the core sets its flag and counts on a watchdog
// reset) makes loop() stop refreshing the watchdog, so the board does reboot.
void test_upload_request_lets_watchdog_reboot() {
  shim::power_up();
  CHECK_EQ(host_send("J 1 1 1", 100), "OK 1 1 1\n");
  run_until(400);
  CHECK(shim::resets == 0);
  is_watchdog_reset_in_progress_for_upload = true;
  run_until(600);
  CHECK(shim::resets == 1);
  CHECK(shim::last_reset_ns > 400 * kMs && shim::last_reset_ns <= 410 * kMs + 174762667);
  CHECK(valves_driven(LOW, LOW));
}
#else
// WiFi: availableForWrite() says 0 ("unknown"), yet replies go out, each pass bounded by wire time.
void test_uart_reply_sent_with_unknown_room() {
  shim::power_up();
  CHECK(Serial.availableForWrite() == 0);
  Serial.rx.insert(Serial.rx.end(), {'J', ' ', '1', ' ', '0', ' ', '5', '\n'});
  const Pass p = pass_at(100);
  CHECK_EQ(p.tx, "OK 1 0 5\n");
  CHECK(p.took_ns == wire_ns(9));
  CHECK(valves_driven(HIGH, LOW));
}
#endif

// A flood of requests: every pass stays within two replies' wire time, all are answered in turn,
// and the MCU watchdog never trips.
void test_flood_keeps_passes_short() {
  shim::power_up();
  const int kLines = 300;
  for (int i = 0; i < kLines; ++i) {
    Serial.rx.push_back('V');
    Serial.rx.push_back('\n');
  }
  std::string out;
  uint64_t longest = 0;
  int passes = 0;
  shim::at_ms(100);
  while (!Serial.rx.empty() && passes < 10000) {
    const Pass p = pass_at(0);  // back to back, as the board runs loop()
    out += p.tx;
    if (p.took_ns > longest) longest = p.took_ns;
    ++passes;
  }
  CHECK(Serial.rx.empty());
  CHECK(count(out, "JAWS ") == static_cast<size_t>(kLines));
  CHECK(longest <= wire_ns(2 * (jaw::kReplyCap - 1)));  // ~11 ms at 115200
  CHECK(shim::resets == 0);
}

// Ten seconds of normal traffic, a pass every millisecond: the MCU watchdog never trips.
void test_healthy_loop_never_trips_mcu_watchdog() {
  shim::power_up();
  CHECK(shim::wdt.running);
  CHECK(WDT.getTimeout() == 174);
  CHECK(WDT.getTimeout() < WATCHDOG_MS);
  std::string out;
  unsigned seq = 0;
  for (uint64_t t = 1; t <= 10000; ++t) {
    if (t % 100 == 0) {
      ++seq;
      const std::string line = t % 1000 == 0 ? "J " + std::to_string((t / 1000) & 1) + " 1 " +
                                                   std::to_string(seq)
                                             : "H " + std::to_string(seq);
      for (char c : line + "\n") Serial.rx.push_back(c);
    }
    out += pass_at(t).tx;
  }
  CHECK(shim::resets == 0);
  CHECK(count(out, "OK ") == 10 && count(out, "HB ") == 90);
  CHECK(count(out, "WD ") == 0);
}

// loop() hangs in a write that never returns: the MCU watchdog resets the board, whose valves come
// back de-energised (not in SAFE_STATE: HOLD would have kept them closed) and in BOOT.
void test_hung_loop_resets_to_power_on_state() {
  shim::power_up();
  CHECK_EQ(host_send("J 1 1 1", 100), "OK 1 1 1\n");
  CHECK(valves_driven(HIGH, HIGH));
  CHECK_EQ(host_send("H 2", 200), "HB 2 1 1 RUN 0\n");

  Serial.wedged = true;
  shim::pin_log.clear();
  for (char c : std::string("H 3\n")) Serial.rx.push_back(c);
  const Pass p = pass_at(250);
  CHECK(!p.hung);
  CHECK(shim::resets == 1);
  // The last refresh was at the start of the 250 ms pass; the watchdog fired 174.76 ms later.
  CHECK(shim::last_reset_ns == 250 * kMs + 174762667);
  // At the reset the pins let go; setup() drives them de-energised before Serial.begin(), and
  // nothing energises them.
  const std::string pins = shim::pin_log;
  const std::string left = std::to_string(PIN_VALVE_LEFT), right = std::to_string(PIN_VALVE_RIGHT);
  const std::string want_pins = "reset " + left + "=0 " + right + "=0 " +
                                std::to_string(PIN_STATUS_LED) + "=0 begin ";
  CHECK_EQ(pins.substr(0, want_pins.size()), want_pins);
  CHECK(pins.find(" " + left + "=1") == std::string::npos);
  CHECK(pins.find(" " + right + "=1") == std::string::npos);
  CHECK(valves_driven(LOW, LOW));
  CHECK(shim::pin_level[LED_BUILTIN] == LOW);  // BOOT
  CHECK(shim::wdt.running);                    // setup() started it again
  CHECK(shim::boot_ns == shim::last_reset_ns + shim::kBootloaderWaitNs);  // millis() restarted
#ifdef NO_USB
  // The bridge kept the host's port open: the host sees the boot banner and knows.
  CHECK_EQ(p.tx, "JAWS fw=1.0.0 proto=1 safe=HOLD wd_ms=500\n");
#else
  // The board left the USB bus: the banner is lost; the host finds it again and reopens the port.
  CHECK_EQ(p.tx, "");
  Serial.host_open = true;
#endif
  CHECK_EQ(host_send("S", 20), "ST 0 0 BOOT 0 20\n");
  run_until(1000);  // BOOT: the protocol watchdog is not armed, nothing moves
  CHECK(valves_driven(LOW, LOW));
  CHECK(shim::resets == 1);
  CHECK_EQ(host_send("J 0 1 4", 1010), "OK 0 1 4\n");
  CHECK(valves_driven(LOW, HIGH));
}

}  // namespace

int main() {
  shim::on_reset = reinit_sketch_statics;
  test_watchdog_stand_in();
  test_commands_and_protocol_watchdog();
#ifndef NO_USB
  test_usb_reply_dropped_when_room_too_small();
  test_upload_request_lets_watchdog_reboot();
#else
  test_uart_reply_sent_with_unknown_room();
#endif
  test_flood_keeps_passes_short();
  test_healthy_loop_never_trips_mcu_watchdog();
  test_hung_loop_resets_to_power_on_state();
  return mini_test::summary(kBoard);
}
