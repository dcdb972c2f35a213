// Cross-compile check for the board's Cortex-M4 (arm-none-eabi-g++): the sketch, protocol header
// included, must build with the embedded flags the Arduino Renesas core uses (no exceptions, no
// RTTI, -Os) against the core's declarations in arm_core/; once as is (Minima, USB CDC serial) and
// once with -DNO_USB (WiFi, UART serial). Compiled, not linked: the core itself is not here.
#include "../jaw_valves.ino"
