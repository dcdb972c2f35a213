// A dozen lines of test runner: CHECK records failures and keeps going; main() returns non-zero.
#ifndef MINI_TEST_H
#define MINI_TEST_H

#include <cstdio>
#include <cstring>
#include <string>

namespace mini_test {
inline int& failures() { static int n = 0; return n; }
inline int& checks() { static int n = 0; return n; }
inline void check(bool ok, const char* expr, const char* file, int line) {
  ++checks();
  if (!ok) {
    ++failures();
    std::fprintf(stderr, "%s:%d: CHECK failed: %s\n", file, line, expr);
  }
}
inline void check_eq(const std::string& got, const std::string& want, const char* expr,
                     const char* file, int line) {
  ++checks();
  if (got != want) {
    ++failures();
    std::fprintf(stderr, "%s:%d: %s\n  got:  \"%s\"\n  want: \"%s\"\n", file, line, expr,
                 got.c_str(), want.c_str());
  }
}
inline int summary(const char* name) {
  std::printf("%s: %d checks, %d failures\n", name, checks(), failures());
  return failures() == 0 ? 0 : 1;
}
}  // namespace mini_test

#define CHECK(cond) mini_test::check((cond), #cond, __FILE__, __LINE__)
#define CHECK_EQ(got, want) mini_test::check_eq((got), (want), #got, __FILE__, __LINE__)

#endif  // MINI_TEST_H
