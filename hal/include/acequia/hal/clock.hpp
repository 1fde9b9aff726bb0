#pragma once
// The one monotonic clock of the project (the HAL, the runtime, benchmarks and tests read it here).
#include <time.h>

#include <cmath>
#include <cstdint>

namespace acequia::hal {

// CLOCK_MONOTONIC in nanoseconds. RT-safe (vDSO, no system call on Linux).
inline std::int64_t mono_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000LL + ts.tv_nsec;
}
// Seconds to nanoseconds, rounded.
inline std::int64_t to_ns(double s) noexcept {
  return static_cast<std::int64_t>(std::llround(s * 1e9));
}

}  // namespace acequia::hal
