// Host stand-in for the parts of the Arduino Renesas core (Uno R4) the sketch uses, so the real
// sketch runs under g++: a simulated clock, pins, Serial and (WDT.h) the hardware watchdog, with
// resets. Test-only; never flashed. Behaviour copied from the core is noted where it matters.
//
// Serial follows the board the test is built for, as the core's Arduino.h maps it: by default the
// Minima's USB CDC serial, with -DNO_USB the Uno R4 WiFi's UART to its ESP32-S3 USB bridge.
#ifndef ARDUINO_SHIM_H
#define ARDUINO_SHIM_H

#include <stddef.h>
#include <stdint.h>

#include <deque>
#include <functional>
#include <stdexcept>
#include <string>

// Types as ArduinoCore-API's Common.h declares them, so an argument the board would reject fails
// here too.
enum PinStatus { LOW = 0, HIGH = 1 };
enum PinMode { INPUT = 0, OUTPUT = 1 };
typedef uint8_t pin_size_t;
#define LED_BUILTIN 13

void setup();
void loop();

namespace shim {

constexpr uint64_t kPclkbHz = 24000000;  // the WDT's clock on both boards: HOCO 48 MHz / 2
constexpr uint64_t kBootloaderWaitNs = 500000000;  // the R4 bootloader waits 500 ms after any reset
constexpr uint64_t kHangLimitNs = 10000000000;  // a spin this long with no watchdog: a hung board
constexpr size_t kUsbTxFifo = 256;              // CFG_TUD_CDC_TX_BUFSIZE at full speed (Minima)

// Thrown where the CPU was when the watchdog fired; step() catches it and resets the board.
struct McuReset {};
// Thrown when sketch code spun for kHangLimitNs with no watchdog to end it: loop() never returns.
struct Hung : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// The WDT peripheral and the library object's state. A reset clears both: in the RA4M1's register
// start mode the watchdog stays stopped until the sketch configures it again.
struct Watchdog {
  bool running = false;
  uint64_t period_cycles = 0;  // PCLKB cycles until it fires: reload count times clock division
  uint64_t last_refresh_ns = 0;
  uint32_t timeout_ms = 0;     // what the library's getTimeout() reports (rounded down)
};

inline uint64_t now_ns = 0;      // simulated time since the test began
inline uint64_t boot_ns = 0;     // when the sketch's millis() started counting
inline int pin_level[32] = {};   // output latch (PODR)
inline int pin_mode[32] = {};    // INPUT = high impedance
inline std::string pin_log;      // "<pin>=<Z|0|1> " for every change of what a pin drives, and
                                 // "reset " and "begin " (Serial.begin()) to place them in time
inline Watchdog wdt;
inline int resets = 0;           // watchdog resets since power_up()
inline uint64_t last_reset_ns = 0;
// Called at every reset before setup(): the test re-creates the sketch's statics there, as the
// startup code re-initialises RAM on the board (the shim cannot re-run static initialisers).
inline std::function<void()> on_reset;

inline uint64_t watchdog_deadline_ns() {
  return wdt.last_refresh_ns + (wdt.period_cycles * 1000000000u + kPclkbHz - 1) / kPclkbHz;
}

// Time passing inside sketch code (bytes going out on a wire, a spin): the watchdog fires when due.
inline void advance_ns(uint64_t ns) {
  if (wdt.running && now_ns + ns >= watchdog_deadline_ns()) {
    now_ns = watchdog_deadline_ns();
    throw McuReset{};
  }
  now_ns += ns;
}

// The next host event happens at board time ms (ms since the sketch started); never goes back.
inline void at_ms(uint64_t ms) {
  const uint64_t t = boot_ns + ms * 1000000u;
  if (t > now_ns) now_ns = t;
}

inline void log_pin(uint8_t pin) {
  pin_log += std::to_string(pin) + "=" +
             (pin_mode[pin] == OUTPUT ? std::string(pin_level[pin] ? "1" : "0") : "Z") + " ";
}

}  // namespace shim

// unsigned long is 32 bits on the board: millis() wraps after 49.7 days there, and here.
inline unsigned long millis() {
  return static_cast<uint32_t>((shim::now_ns - shim::boot_ns) / 1000000u);
}

// The core's pinMode() writes the pin's whole PFS register, which clears the output latch: a pin
// switched to OUTPUT drives LOW until the next digitalWrite(), whatever was written before.
inline void pinMode(pin_size_t pin, PinMode mode) {
  shim::pin_mode[pin] = mode;
  if (mode == OUTPUT) shim::pin_level[pin] = LOW;
  shim::log_pin(pin);
}

inline void digitalWrite(pin_size_t pin, PinStatus level) {
  const bool changed = shim::pin_level[pin] != level;
  shim::pin_level[pin] = level;
  if (changed && shim::pin_mode[pin] == OUTPUT) shim::log_pin(pin);
}

class ShimSerial {
 public:
  void begin(unsigned long baud) {
    shim::pin_log += "begin ";
    baud_ = baud;
    begun_ = true;
  }
  int available() { return static_cast<int>(rx.size()); }
  int read() {
    if (rx.empty()) return -1;
    const int c = static_cast<unsigned char>(rx.front());
    rx.pop_front();
    return c;
  }
#ifndef NO_USB
  // USB CDC (_SerialUSB): availableForWrite() is the free space in the TX FIFO, and write() spins,
  // flushing, until everything is in the FIFO: for as long as the host does not take it.
  int availableForWrite() { return static_cast<int>(room); }
  size_t write(const uint8_t* data, size_t n) {
    if (wedged) spin_forever();
    if (!host_open) return 0;  // no DTR: the core returns at once
    size_t sent = 0;
    const uint64_t spin_since = shim::now_ns;
    while (sent < n) {
      if (room == 0) {
        shim::advance_ns(1000);  // tud_cdc_write_flush() and try again
        if (shim::now_ns - spin_since > shim::kHangLimitNs) {
          throw shim::Hung("Serial.write() waited 10 s for a host that does not read");
        }
        continue;
      }
      const size_t k = room < n - sent ? room : n - sent;
      tx.append(reinterpret_cast<const char*>(data) + sent, k);
      sent += k;
      if (!host_reading) room -= k;
    }
    return n;
  }
#else
  // The WiFi board's UART: availableForWrite() is Print's default 0 ("unknown"); write() returns
  // once the bytes are on the wire, 10 bits each at the baud rate (no flow control on this UART).
  int availableForWrite() { return 0; }
  size_t write(const uint8_t* data, size_t n) {
    if (wedged) spin_forever();
    if (!begun_ || baud_ == 0) return 0;
    shim::advance_ns((n * 10u * 1000000000u + baud_ - 1) / baud_);
    tx.append(reinterpret_cast<const char*>(data), n);
    return n;
  }
#endif
  unsigned long baud() const { return baud_; }

  // The MCU resets. USB: the board leaves the bus, the host's port goes away with what it had not
  // read, and the host must open it again (host_open). UART: the bridge and the host's port stay.
  void reset() {
    rx.clear();
    room = shim::kUsbTxFifo;
    wedged = false;
    begun_ = false;
    baud_ = 0;
#ifndef NO_USB
    host_open = false;
#endif
  }

  std::deque<char> rx;    // bytes the host sent, not yet read by the sketch
  std::string tx;         // bytes the sketch wrote (that reached the host)
  size_t room = shim::kUsbTxFifo;  // USB: free TX FIFO space
  bool host_reading = true;  // USB: the host drains the FIFO at once; false: it fills, stays full
  bool host_open = true;     // USB: the host has the port open (DTR)
  bool wedged = false;       // test hook: write() never returns (a stalled driver, a bug)

 private:
  [[noreturn]] void spin_forever() {
    const uint64_t since = shim::now_ns;
    for (;;) {
      shim::advance_ns(1000);
      if (shim::now_ns - since > shim::kHangLimitNs) {
        throw shim::Hung("Serial.write() never returned and nothing reset the board");
      }
    }
  }

  unsigned long baud_ = 0;
  bool begun_ = false;
};

inline ShimSerial Serial;

#ifndef NO_USB
// The core's flag (usb/SerialUSB.cpp) for "a host asked for the bootloader; reboot by watchdog".
inline bool is_watchdog_reset_in_progress_for_upload = false;
#endif

namespace shim {

inline void clear_board() {
  for (int p = 0; p < 32; ++p) {
    pin_mode[p] = INPUT;  // every port pin comes out of reset as a high-impedance input
    pin_level[p] = LOW;
  }
  wdt = Watchdog{};
  Serial.reset();
#ifndef NO_USB
  is_watchdog_reset_in_progress_for_upload = false;
#endif
  if (on_reset) on_reset();
}

// A watchdog reset: the pins let go at once, the bootloader waits, then the sketch starts again.
inline void watchdog_reset() {
  ++resets;
  last_reset_ns = now_ns;
  pin_log += "reset ";
  clear_board();
  now_ns += kBootloaderWaitNs;
  boot_ns = now_ns;
  for (int nested = 0;; ++nested) {
    try {
      setup();
      return;
    } catch (const McuReset&) {
      if (nested > 3) throw Hung("setup() keeps tripping the watchdog");
      ++resets;
      last_reset_ns = now_ns;
      clear_board();
      now_ns += kBootloaderWaitNs;
      boot_ns = now_ns;
    }
  }
}

// A fresh board at time zero with the host's port open; runs setup().
inline void power_up() {
  now_ns = boot_ns = 0;
  resets = 0;
  last_reset_ns = 0;
  pin_log.clear();
  clear_board();
  Serial.tx.clear();
  Serial.host_reading = true;
  Serial.host_open = true;
  setup();
}

// One pass of loop(), as the core's main() runs it. A watchdog that ran out since the last pass, or
// runs out during this one, resets the board (the hardware counts whether or not code looks).
inline void step() {
  try {
    if (wdt.running && now_ns >= watchdog_deadline_ns()) {
      now_ns = watchdog_deadline_ns();
      throw McuReset{};
    }
    loop();
  } catch (const McuReset&) {
    watchdog_reset();
  }
}

}  // namespace shim

#endif  // ARDUINO_SHIM_H
