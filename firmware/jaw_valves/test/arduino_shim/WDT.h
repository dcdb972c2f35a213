// Host stand-in for the Renesas core's WDT library (libraries/WDT in ArduinoCore-renesas): the same
// API, range check and rounding, driving the shim's simulated watchdog (see Arduino.h). Test-only.
//
// The library turns a timeout into the RA4M1 watchdog's settings: the smallest clock division
// (1, 4, 16, 32, 64, 128, 256, 512, 2048, 8192 of PCLKB) whose longest period (16384 counts) covers
// the timeout, then the smallest reload count (128, 512, ..., 16384) that does. The period is
// therefore at least the timeout asked for, often more: 150 ms becomes 16384 x 256 / 24 MHz =
// 174.8 ms. Above 16384 x 8192 / 24 MHz = 5592 ms begin() fails.
#ifndef WDT_SHIM_H
#define WDT_SHIM_H

#include <stdint.h>

#include "Arduino.h"

class WDTimer {
 public:
  // 1 on success (or when already started: the library ignores a second begin()), 0 when the
  // timeout is longer than the hardware allows.
  int begin(uint32_t timeout_ms) {
    if (shim::wdt.running) return 1;
    static const uint32_t kDivisions[] = {1, 4, 16, 32, 64, 128, 256, 512, 2048, 8192};
    static const uint32_t kReloads[] = {128, 512, 1024, 2048, 4096, 8192, 16384};
    const uint32_t ticks_ms = static_cast<uint32_t>(shim::kPclkbHz / 1000);
    if (timeout_ms > 16384u * 8192u / ticks_ms) return 0;
    uint32_t div = 8192;
    for (uint32_t d : kDivisions) {
      if (timeout_ms <= 16384u * d / ticks_ms) {
        div = d;
        break;
      }
    }
    uint32_t reload = 16384;
    for (uint32_t r : kReloads) {
      if (timeout_ms <= r * div / ticks_ms) {
        reload = r;
        break;
      }
    }
    shim::wdt.running = true;
    shim::wdt.period_cycles = static_cast<uint64_t>(reload) * div;
    shim::wdt.timeout_ms = reload * div / ticks_ms;
    shim::wdt.last_refresh_ns = shim::now_ns;  // begin() refreshes once, which starts the count
    return 1;
  }

  // Restarts the count. A refresh that comes after the period has run out comes too late: the
  // board has already reset (the shim notices here, because it only keeps time when told).
  void refresh() {
    if (!shim::wdt.running) return;
    if (shim::now_ns >= shim::watchdog_deadline_ns()) {
      shim::now_ns = shim::watchdog_deadline_ns();
      throw shim::McuReset{};
    }
    shim::wdt.last_refresh_ns = shim::now_ns;
  }

  uint32_t getTimeout() { return shim::wdt.running ? shim::wdt.timeout_ms : 0; }
};

inline WDTimer WDT;

#endif  // WDT_SHIM_H
