// Replays a timed byte script through jaw_protocol.h and prints every board output, so a test can
// check that the Python fake firmware answers byte-for-byte the same.
// Usage: jaw_script <HOLD|OPEN|CLOSE> <watchdog_ms> < script
// Script lines: "<t_ms> [<hex bytes>]": tick at t_ms, then feed the bytes at t_ms.
// Output lines: "<t_ms> <line>" for the banner (t=0) and each reply, then "<t_ms> = <l> <r> <mode>"
// after each script line (the valve outputs).
#include "../jaw_protocol.h"

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <sstream>
#include <string>

namespace {

void print_replies(uint32_t t, const char* text, size_t n) {
  std::string s(text, n);
  size_t start = 0;
  while (start < s.size()) {
    const size_t end = s.find('\n', start);
    std::printf("%lu %s\n", static_cast<unsigned long>(t), s.substr(start, end - start).c_str());
    start = end + 1;
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: jaw_script <HOLD|OPEN|CLOSE> <watchdog_ms> < script\n");
    return 2;
  }
  jaw::Config cfg;
  const std::string safe = argv[1];
  cfg.safe_state = safe == "OPEN" ? jaw::SafeState::Open
                   : safe == "CLOSE" ? jaw::SafeState::Close : jaw::SafeState::Hold;
  cfg.watchdog_ms = static_cast<uint32_t>(std::strtoul(argv[2], nullptr, 10));
  jaw::Protocol p(cfg);
  char out[jaw::kReplyCap];
  print_replies(0, out, p.banner(out, sizeof(out)));
  std::string line;
  while (std::getline(std::cin, line)) {
    std::istringstream in(line);
    unsigned long t = 0;
    std::string hex;
    if (!(in >> t)) continue;
    in >> hex;
    const uint32_t now = static_cast<uint32_t>(t);
    print_replies(now, out, p.tick(now, out, sizeof(out)));
    for (size_t i = 0; i + 1 < hex.size(); i += 2) {
      const char c = static_cast<char>(std::strtoul(hex.substr(i, 2).c_str(), nullptr, 16));
      print_replies(now, out, p.on_byte(c, now, out, sizeof(out)));
    }
    std::printf("%lu = %d %d %s\n", t, p.left() ? 1 : 0, p.right() ? 1 : 0,
                jaw::mode_name(p.mode()));
  }
  return 0;
}
