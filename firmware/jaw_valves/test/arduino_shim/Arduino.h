// Minimal host stand-in for the Arduino API the sketch uses, so the real sketch runs under g++:
// a scripted Serial, recorded pin levels and a settable millis(). Test-only; never flashed.
#ifndef ARDUINO_SHIM_H
#define ARDUINO_SHIM_H

#include <stddef.h>
#include <stdint.h>

#include <deque>
#include <string>

#define HIGH 1
#define LOW 0
#define OUTPUT 1
#define INPUT 0
#define LED_BUILTIN 13

namespace shim {
extern uint32_t now_ms;
extern int pin_level[32];
extern int pin_mode[32];
}  // namespace shim

inline uint32_t millis() { return shim::now_ms; }
inline void pinMode(uint8_t pin, uint8_t mode) { shim::pin_mode[pin] = mode; }
inline void digitalWrite(uint8_t pin, uint8_t level) { shim::pin_level[pin] = level; }

class ShimSerial {
 public:
  void begin(unsigned long baud) { baud_ = baud; }
  int available() { return static_cast<int>(rx.size()); }
  int availableForWrite() { return write_room; }
  int read() {
    if (rx.empty()) return -1;
    const int c = static_cast<unsigned char>(rx.front());
    rx.pop_front();
    return c;
  }
  size_t write(const uint8_t* data, size_t n) {
    tx.append(reinterpret_cast<const char*>(data), n);
    return n;
  }
  unsigned long baud() const { return baud_; }

  std::deque<char> rx;   // bytes the host sent, not yet read by the sketch
  std::string tx;        // bytes the sketch wrote
  int write_room = 256;  // what availableForWrite() reports

 private:
  unsigned long baud_ = 0;
};

extern ShimSerial Serial;

#endif  // ARDUINO_SHIM_H
