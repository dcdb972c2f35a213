// Runs the real sketch (jaw_valves.ino) on the host under arduino_shim: checks that commands reach
// the valve pins, the watchdog drives them to the safe state, and the baud rate is not 1200.
// Build: g++ -std=c++17 -I arduino_shim test_sketch.cpp
#include <Arduino.h>

#include <string>

#include "../jaw_valves.ino"  // the sketch itself, pins and configuration included
#include "mini_test.h"

ShimSerial Serial;
namespace shim {
uint32_t now_ms = 0;
int pin_level[32] = {};
int pin_mode[32] = {};
}  // namespace shim

namespace {

std::string host_send(const std::string& line, uint32_t at_ms) {
  shim::now_ms = at_ms;
  for (char c : line + "\n") Serial.rx.push_back(c);
  Serial.tx.clear();
  loop();
  return Serial.tx;
}

std::string run_until(uint32_t at_ms) {
  Serial.tx.clear();
  for (uint32_t t = shim::now_ms; t <= at_ms; t += 10) {
    shim::now_ms = t;
    loop();
  }
  return Serial.tx;
}

}  // namespace

int main() {
  setup();
  CHECK(Serial.baud() == 115200);
  CHECK(shim::pin_mode[PIN_VALVE_LEFT] == OUTPUT && shim::pin_mode[PIN_VALVE_RIGHT] == OUTPUT);
  CHECK(shim::pin_level[PIN_VALVE_LEFT] == LOW && shim::pin_level[PIN_VALVE_RIGHT] == LOW);
  CHECK_EQ(Serial.tx, "JAWS fw=1.0.0 proto=1 safe=HOLD wd_ms=500\n");

  CHECK_EQ(host_send("J 1 0 1", 100), "OK 1 0 1\n");
  CHECK(shim::pin_level[PIN_VALVE_LEFT] == HIGH && shim::pin_level[PIN_VALVE_RIGHT] == LOW);
  CHECK(shim::pin_level[LED_BUILTIN] == HIGH);  // RUN
  CHECK_EQ(host_send("J 1 1 2", 200), "OK 1 1 2\n");
  CHECK(shim::pin_level[PIN_VALVE_RIGHT] == HIGH);

  // The host falls silent: the watchdog trips once and HOLD keeps both valves energised.
  CHECK_EQ(run_until(1000), "WD 1 1 1\n");
  CHECK(shim::pin_level[PIN_VALVE_LEFT] == HIGH && shim::pin_level[PIN_VALVE_RIGHT] == HIGH);
  CHECK_EQ(host_send("H 3", 1010), "HB 3 1 1 SAFE 1\n");

  // A host that stopped reading: a reply that does not fit is dropped, the valves still move.
  Serial.write_room = 4;
  CHECK_EQ(host_send("J 0 0 4", 1100), "");
  CHECK(shim::pin_level[PIN_VALVE_LEFT] == LOW && shim::pin_level[PIN_VALVE_RIGHT] == LOW);
  Serial.write_room = 256;
  CHECK_EQ(host_send("S", 1110), "ST 0 0 RUN 1 1110\n");
  return mini_test::summary("test_sketch");
}
