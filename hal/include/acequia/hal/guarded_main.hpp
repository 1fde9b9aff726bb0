#pragma once
// Every executable's main() runs its body through guarded_main: an exception that nothing inside
// caught (a bug, or std::bad_alloc during start-up) ends the program with one line on stderr naming
// it and exit code 70 (EX_SOFTWARE, sysexits.h), where it would otherwise reach std::terminate and
// abort without saying what was thrown. Expected errors (bad config, bad arguments, a bus that
// will not open) never get here: each tool reports those itself with its own exit codes.
#include <cstdio>
#include <exception>

namespace acequia {

inline constexpr int kExitInternalError = 70;

template <class Body>
int guarded_main(const char* prog, Body&& body) noexcept {
  try {
    return body();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: internal error: %s\n", prog, e.what());
  } catch (...) {
    std::fprintf(stderr, "%s: internal error: unknown exception\n", prog);
  }
  return kExitInternalError;
}

}  // namespace acequia
