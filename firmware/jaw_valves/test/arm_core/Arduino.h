// Declarations only, for the Cortex-M4 compile check (arm_check.cpp): the signatures the sketch
// uses from the Arduino Renesas core (cores/arduino/Arduino.h, Serial.h, usb/SerialUSB.h and
// ArduinoCore-API's Common.h and Print.h), so the sketch compiles for the board's CPU as it would
// against the core. Nothing here is defined: the check compiles, it does not link or run.
#ifndef ARDUINO_ARM_DECLS_H
#define ARDUINO_ARM_DECLS_H

#include <stddef.h>
#include <stdint.h>

extern "C" {
typedef enum { LOW = 0, HIGH = 1, CHANGE = 2, FALLING = 3, RISING = 4 } PinStatus;
typedef enum {
  INPUT = 0x0,
  OUTPUT = 0x1,
  INPUT_PULLUP = 0x2,
  INPUT_PULLDOWN = 0x3,
  OUTPUT_OPENDRAIN = 0x4
} PinMode;
typedef uint8_t pin_size_t;
void pinMode(pin_size_t pinNumber, PinMode pinMode);
void digitalWrite(pin_size_t pinNumber, PinStatus status);
unsigned long millis(void);
void setup(void);
void loop(void);
}

#define PIN_LED (13u)
#define LED_BUILTIN PIN_LED

namespace arduino {
class Print {
 public:
  virtual size_t write(uint8_t) = 0;
  virtual size_t write(const uint8_t* buffer, size_t size);
  virtual int availableForWrite() { return 0; }  // "a single write may block"
  virtual void flush() {}
};
class HardwareSerial : public Print {
 public:
  virtual void begin(unsigned long) = 0;
  virtual int available(void) = 0;
  virtual int read(void) = 0;
};
}  // namespace arduino

// Uno R4 Minima: USB CDC.
class _SerialUSB : public arduino::HardwareSerial {
 public:
  void begin(unsigned long baud) override;
  int available() override;
  int read() override;
  int availableForWrite() override;
  size_t write(uint8_t c) override;
  size_t write(const uint8_t* buf, size_t size) override;
};

// Uno R4 WiFi: the UART to the USB bridge (no availableForWrite() of its own).
class UART : public arduino::HardwareSerial {
 public:
  void begin(unsigned long) override;
  int available(void) override;
  int read(void) override;
  size_t write(uint8_t c) override;
  size_t write(uint8_t* c, size_t len);
  using Print::write;
};

extern _SerialUSB SerialUSB;
extern UART _UART1_;

#ifndef NO_USB
#define Serial SerialUSB
#else
#define Serial _UART1_
#endif

#endif  // ARDUINO_ARM_DECLS_H
