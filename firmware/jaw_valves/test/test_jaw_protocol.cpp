// Host unit tests of jaw_protocol.h: every command, every error, the watchdog and its safe states.
#include "../jaw_protocol.h"

#include <string>

#include "mini_test.h"

namespace {

// Sends one line (a '\n' is appended) at now_ms; returns every reply produced, concatenated.
std::string send(jaw::Protocol& p, const std::string& line, uint32_t now_ms) {
  std::string replies;
  char out[jaw::kReplyCap];
  const std::string bytes = line + "\n";
  for (char c : bytes) {
    const size_t n = p.on_byte(c, now_ms, out, sizeof(out));
    replies.append(out, n);
  }
  return replies;
}

std::string tick(jaw::Protocol& p, uint32_t now_ms) {
  char out[jaw::kReplyCap];
  const size_t n = p.tick(now_ms, out, sizeof(out));
  return std::string(out, n);
}

void test_banner_and_version() {
  jaw::Protocol p;
  char out[jaw::kReplyCap];
  const size_t n = p.banner(out, sizeof(out));
  CHECK_EQ(std::string(out, n), "JAWS fw=1.0.0 proto=1 safe=HOLD wd_ms=500\n");
  CHECK_EQ(send(p, "V", 0), "JAWS fw=1.0.0 proto=1 safe=HOLD wd_ms=500\n");
  jaw::Protocol q(jaw::Config{jaw::SafeState::Open, 250});
  CHECK_EQ(send(q, "V", 0), "JAWS fw=1.0.0 proto=1 safe=OPEN wd_ms=250\n");
  CHECK(p.banner(out, 8) == 0);  // too small a buffer writes nothing rather than a torn line
}

void test_set_ack_and_state() {
  jaw::Protocol p;
  CHECK(p.mode() == jaw::Mode::Boot);
  CHECK(!p.left() && !p.right());
  CHECK_EQ(send(p, "S", 5), "ST 0 0 BOOT 0 5\n");
  CHECK_EQ(send(p, "J 1 0 7", 10), "OK 1 0 7\n");
  CHECK(p.left() && !p.right());
  CHECK(p.mode() == jaw::Mode::Run);
  CHECK_EQ(send(p, "H 8", 20), "HB 8 1 0 RUN 0\n");
  CHECK_EQ(send(p, "J 1 1 00042", 30), "OK 1 1 42\n");  // leading zeros dropped
  CHECK_EQ(send(p, "J 1 1 65535", 30), "OK 1 1 65535\n");
  CHECK_EQ(send(p, "S", 40), "ST 1 1 RUN 0 40\n");
  CHECK_EQ(send(p, "  J\t0  1   9 ", 50), "OK 0 1 9\n");  // spaces and tabs separate
}

void test_line_endings() {
  jaw::Protocol p;
  CHECK_EQ(send(p, "J 1 1 3\r", 0), "OK 1 1 3\n");  // CRLF
  CHECK_EQ(send(p, "", 0), "");                      // blank line: no reply
  CHECK_EQ(send(p, "\r", 0), "");
  CHECK_EQ(send(p, "   ", 0), "");
}

void test_malformed_lines() {
  jaw::Protocol p;
  CHECK_EQ(send(p, "X", 0), "ERR CMD\n");
  CHECK_EQ(send(p, "JJ 1 1 1", 0), "ERR CMD\n");
  CHECK_EQ(send(p, "j 1 1 1", 0), "ERR CMD\n");  // case-sensitive
  CHECK_EQ(send(p, "J 1 1", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 2 1 1", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 1 01 1", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 1 1 65536", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 1 1 123456", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 1 1 -1", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 1 1 1 1", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "J 1 1 1 1 1 1 1", 0), "ERR ARG\n");  // more tokens than the parser keeps
  CHECK_EQ(send(p, "H", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "H x", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "S 1", 0), "ERR ARG\n");
  CHECK_EQ(send(p, "V 1", 0), "ERR ARG\n");
  CHECK(!p.left() && !p.right());  // nothing malformed moved a valve
  CHECK(p.mode() == jaw::Mode::Boot);
  // A 32-byte line is accepted; 33 bytes is too long and the whole line is discarded.
  CHECK_EQ(send(p, "J 1 1 1" + std::string(25, ' '), 0), "OK 1 1 1\n");
  CHECK_EQ(send(p, "J 0 0 2" + std::string(26, ' '), 0), "ERR LONG\n");
  CHECK(p.left() && p.right());
  CHECK_EQ(send(p, std::string(500, 'J'), 0), "ERR LONG\n");
  CHECK_EQ(send(p, "J 0 0 3", 0), "OK 0 0 3\n");  // and the parser recovered
}

void test_watchdog_hold() {
  jaw::Protocol p;  // default: HOLD, 500 ms
  CHECK_EQ(tick(p, 100000), "");  // not armed before the first J
  CHECK_EQ(send(p, "J 1 1 1", 1000), "OK 1 1 1\n");
  CHECK_EQ(tick(p, 1500), "");    // exactly the timeout: still fine
  CHECK_EQ(send(p, "H 2", 1500), "HB 2 1 1 RUN 0\n");  // heartbeat re-arms
  CHECK_EQ(tick(p, 1999), "");
  CHECK_EQ(send(p, "XYZ", 1999), "ERR CMD\n");  // invalid lines do not re-arm
  CHECK_EQ(tick(p, 2001), "WD 1 1 1\n");
  CHECK(p.mode() == jaw::Mode::Safe);
  CHECK(p.left() && p.right());  // HOLD keeps both jaws closed: the carcass is not dropped
  CHECK_EQ(tick(p, 5000), "");   // latched: trips once
  CHECK_EQ(send(p, "H 3", 5000), "HB 3 1 1 SAFE 1\n");  // heartbeats do not leave SAFE
  CHECK_EQ(send(p, "S", 5001), "ST 1 1 SAFE 1 5001\n");
  CHECK_EQ(send(p, "J 0 1 4", 6000), "OK 0 1 4\n");  // an explicit J does
  CHECK(p.mode() == jaw::Mode::Run);
  CHECK_EQ(tick(p, 6600), "WD 0 1 2\n");
  CHECK(p.trips() == 2);
}

void test_watchdog_open_close() {
  jaw::Protocol open_on_trip(jaw::Config{jaw::SafeState::Open, 100});
  send(open_on_trip, "J 1 1 1", 0);
  CHECK_EQ(tick(open_on_trip, 101), "WD 0 0 1\n");
  CHECK(!open_on_trip.left() && !open_on_trip.right());
  jaw::Protocol close_on_trip(jaw::Config{jaw::SafeState::Close, 100});
  send(close_on_trip, "J 0 1 1", 0);
  CHECK_EQ(tick(close_on_trip, 101), "WD 1 1 1\n");
  CHECK(close_on_trip.left() && close_on_trip.right());
}

void test_millis_wraparound() {
  jaw::Protocol p;
  send(p, "J 1 0 1", 0xFFFFFF00u);
  CHECK_EQ(tick(p, 0x000000F0u), "");  // 496 ms later, across the wrap
  CHECK_EQ(tick(p, 0x00000100u), "WD 1 0 1\n");
}

}  // namespace

int main() {
  test_banner_and_version();
  test_set_ack_and_state();
  test_line_endings();
  test_malformed_lines();
  test_watchdog_hold();
  test_watchdog_open_close();
  test_millis_wraparound();
  return mini_test::summary("test_jaw_protocol");
}
