// Declarations only, for the Cortex-M4 compile check: the public API of the Renesas core's WDT
// library (libraries/WDT/src/WDT.h), less begin(wdt_cfg_t), which needs the FSP headers.
#ifndef WDT_ARM_DECLS_H
#define WDT_ARM_DECLS_H

#include <stdint.h>

class WDTimer {
 public:
  WDTimer();
  ~WDTimer();
  int begin(uint32_t timeout_ms);
  void refresh();
  uint32_t getTimeout();
  uint32_t getCounter();
};

extern WDTimer WDT;

#endif  // WDT_ARM_DECLS_H
