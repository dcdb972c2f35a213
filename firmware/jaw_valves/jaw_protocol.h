// Line protocol and watchdog of the jaw-valve board (Arduino Uno R4, two 5/2-way solenoid valves).
//
// Everything the board decides lives here, free of Arduino headers, so the host compiler unit-tests
// exactly the logic the sketch runs; the Python fake (diffusion_policy/env/real/fake_arduino.py) is
// a line-by-line port checked against this file. Never allocates, never blocks, never reads a
// clock: the caller passes the time in milliseconds (Arduino millis(), wraps after 49.7 days).
//
// Protocol (version 1), one ASCII line per message, '\n' terminated ('\r' ignored):
//   host -> board             board -> host
//   V                         JAWS fw=<x.y.z> proto=1 safe=<HOLD|OPEN|CLOSE> wd_ms=<n>
//   J <l> <r> <seq>           OK <l> <r> <seq>     l, r in {0, 1}: 1 = valve energised = closed
//   H <seq>                   HB <seq> <l> <r> <mode> <trips>
//   S                         ST <l> <r> <mode> <trips> <uptime_ms>
//   (at boot)                 JAWS ... (the banner, best effort)
//   (watchdog trips)          WD <l> <r> <trips>
//   anything else             ERR CMD | ERR ARG | ERR LONG
// seq is decimal 0..65535 and echoed without leading zeros. mode is BOOT (no J since power-up),
// RUN, or SAFE (watchdog tripped; latched until the next J). Every valid line re-arms the watchdog;
// the watchdog is armed by the first J and trips when no valid line arrived for more than wd_ms.
#ifndef JAW_PROTOCOL_H
#define JAW_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

namespace jaw {

constexpr const char* kFirmwareVersion = "1.0.0";
constexpr unsigned kProtocolVersion = 1;
constexpr size_t kMaxLine = 32;   // bytes of one command line, without its '\n'
constexpr size_t kReplyCap = 64;  // enough for the longest reply, including '\n' and the NUL
constexpr size_t kMaxTokens = 5;  // one more than the longest command, so extra tokens are seen

enum class SafeState : uint8_t { Hold, Open, Close };
enum class Mode : uint8_t { Boot, Run, Safe };

inline const char* safe_state_name(SafeState s) {
  return s == SafeState::Open ? "OPEN" : (s == SafeState::Close ? "CLOSE" : "HOLD");
}

inline const char* mode_name(Mode m) {
  return m == Mode::Run ? "RUN" : (m == Mode::Safe ? "SAFE" : "BOOT");
}

struct Config {
  SafeState safe_state = SafeState::Hold;  // what the valves do when the host falls silent
  uint32_t watchdog_ms = 500;              // silence longer than this trips the watchdog
};

class Protocol {
 public:
  explicit Protocol(Config config = Config()) : config_(config) {}

  // The boot banner, also the reply to "V". Returns the bytes written (0 if cap is too small).
  size_t banner(char* out, size_t cap) const {
    return emit(out, cap, snprintf(out, cap, "JAWS fw=%s proto=%u safe=%s wd_ms=%lu\n",
                                   kFirmwareVersion, kProtocolVersion,
                                   safe_state_name(config_.safe_state),
                                   static_cast<unsigned long>(config_.watchdog_ms)));
  }

  // Feed one received byte. Returns the length of the reply written to out (0: no reply yet).
  size_t on_byte(char c, uint32_t now_ms, char* out, size_t cap) {
    if (c == '\r') return 0;
    if (c != '\n') {
      if (len_ < kMaxLine) {
        line_[len_++] = c;
      } else {
        overflow_ = true;  // keep discarding until the end of the line
      }
      return 0;
    }
    const bool overflow = overflow_;
    const size_t len = len_;
    len_ = 0;
    overflow_ = false;
    if (overflow) return emit(out, cap, snprintf(out, cap, "ERR LONG\n"));
    if (len == 0) return 0;  // blank lines (e.g. a lone "\r\n") are ignored
    line_[len] = '\0';
    return handle_line(now_ms, out, cap);
  }

  // Call often (every loop). Trips the watchdog when due; returns the length of the WD notice.
  size_t tick(uint32_t now_ms, char* out, size_t cap) {
    if (mode_ != Mode::Run) return 0;
    if (static_cast<uint32_t>(now_ms - last_valid_ms_) <= config_.watchdog_ms) return 0;
    mode_ = Mode::Safe;
    ++trips_;
    if (config_.safe_state == SafeState::Open) left_ = right_ = false;
    if (config_.safe_state == SafeState::Close) left_ = right_ = true;
    return emit(out, cap, snprintf(out, cap, "WD %u %u %lu\n", bit(left_), bit(right_),
                                   static_cast<unsigned long>(trips_)));
  }

  bool left() const { return left_; }    // valve output to apply now (true = energised = closed)
  bool right() const { return right_; }
  Mode mode() const { return mode_; }
  uint32_t trips() const { return trips_; }
  const Config& config() const { return config_; }

 private:
  static unsigned bit(bool b) { return b ? 1u : 0u; }

  static size_t emit(char* out, size_t cap, int n) {
    if (n < 0 || static_cast<size_t>(n) >= cap) {
      if (cap > 0) out[0] = '\0';
      return 0;
    }
    return static_cast<size_t>(n);
  }

  static bool parse_bit(const char* s, bool* value) {
    if (s[0] == '\0' || s[1] != '\0') return false;
    if (s[0] != '0' && s[0] != '1') return false;
    *value = s[0] == '1';
    return true;
  }

  static bool parse_seq(const char* s, uint32_t* value) {
    uint32_t v = 0;
    size_t n = 0;
    for (; s[n] != '\0'; ++n) {
      if (n >= 5 || s[n] < '0' || s[n] > '9') return false;
      v = v * 10u + static_cast<uint32_t>(s[n] - '0');
    }
    if (n == 0 || v > 65535u) return false;
    *value = v;
    return true;
  }

  // Splits line_ in place on spaces and tabs; returns the token count (capped at kMaxTokens).
  size_t tokenize(char** tokens) {
    size_t count = 0;
    char* p = line_;
    while (*p != '\0') {
      while (*p == ' ' || *p == '\t') *p++ = '\0';
      if (*p == '\0') break;
      if (count == kMaxTokens) return count + 1;  // too many: the caller rejects it
      tokens[count++] = p;
      while (*p != '\0' && *p != ' ' && *p != '\t') ++p;
    }
    return count;
  }

  size_t handle_line(uint32_t now_ms, char* out, size_t cap) {
    char* tok[kMaxTokens];
    const size_t n = tokenize(tok);
    if (n == 0) return 0;  // only whitespace
    const char* cmd = tok[0];  // set even when there are too many tokens
    if (cmd[0] == '\0' || cmd[1] != '\0' ||
        (cmd[0] != 'V' && cmd[0] != 'J' && cmd[0] != 'H' && cmd[0] != 'S')) {
      return emit(out, cap, snprintf(out, cap, "ERR CMD\n"));
    }
    const char c = cmd[0];
    if (c == 'V') {
      if (n != 1) return error_arg(out, cap);
      last_valid_ms_ = now_ms;
      return banner(out, cap);
    }
    if (c == 'S') {
      if (n != 1) return error_arg(out, cap);
      last_valid_ms_ = now_ms;
      return emit(out, cap, snprintf(out, cap, "ST %u %u %s %lu %lu\n", bit(left_), bit(right_),
                                     mode_name(mode_), static_cast<unsigned long>(trips_),
                                     static_cast<unsigned long>(now_ms)));
    }
    if (c == 'H') {
      uint32_t seq = 0;
      if (n != 2 || !parse_seq(tok[1], &seq)) return error_arg(out, cap);
      last_valid_ms_ = now_ms;
      return emit(out, cap, snprintf(out, cap, "HB %lu %u %u %s %lu\n",
                                     static_cast<unsigned long>(seq), bit(left_), bit(right_),
                                     mode_name(mode_), static_cast<unsigned long>(trips_)));
    }
    // c == 'J'
    bool l = false, r = false;
    uint32_t seq = 0;
    if (n != 4 || !parse_bit(tok[1], &l) || !parse_bit(tok[2], &r) || !parse_seq(tok[3], &seq)) {
      return error_arg(out, cap);
    }
    left_ = l;
    right_ = r;
    mode_ = Mode::Run;
    last_valid_ms_ = now_ms;
    return emit(out, cap, snprintf(out, cap, "OK %u %u %lu\n", bit(left_), bit(right_),
                                   static_cast<unsigned long>(seq)));
  }

  static size_t error_arg(char* out, size_t cap) {
    return emit(out, cap, snprintf(out, cap, "ERR ARG\n"));
  }

  Config config_;
  char line_[kMaxLine + 1] = {};
  size_t len_ = 0;
  bool overflow_ = false;
  bool left_ = false;  // both valves de-energised at power-up, as the pins are after reset
  bool right_ = false;
  Mode mode_ = Mode::Boot;
  uint32_t trips_ = 0;
  uint32_t last_valid_ms_ = 0;
};

}  // namespace jaw

#endif  // JAW_PROTOCOL_H
