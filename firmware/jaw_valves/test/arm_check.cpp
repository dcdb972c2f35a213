// Cross-compile check for the board's Cortex-M4 (arm-none-eabi-g++): the protocol header must build
// with the embedded flags the Arduino Renesas core uses (no exceptions, no RTTI, -Os).
#include "../jaw_protocol.h"

static jaw::Protocol protocol(jaw::Config{jaw::SafeState::Hold, 500});
static char reply[jaw::kReplyCap];

extern "C" unsigned jaw_step(char c, unsigned now_ms) {
  return static_cast<unsigned>(protocol.tick(now_ms, reply, sizeof(reply)) +
                               protocol.on_byte(c, now_ms, reply, sizeof(reply)));
}
