#pragma once
// Real-time set-up and monotonic time. rt_setup() is start-up code: it tries mlockall, a pre-faulted
// stack, SCHED_FIFO and CPU affinity, and reports what it could not do (no privilege) as warnings;
// the loop runs either way.
#include <cstdint>
#include <string>
#include <vector>

namespace acequia::runtime {

std::int64_t mono_ns() noexcept;  // CLOCK_MONOTONIC
double wall_unix_s() noexcept;    // CLOCK_REALTIME (for stamps in files only)
// Sleeps until an absolute CLOCK_MONOTONIC time; returns early (false) if a signal arrived.
bool sleep_until_ns(std::int64_t t_ns) noexcept;

struct RtReport {
  bool memory_locked = false, fifo = false, affinity = false;
  std::vector<std::string> warnings;
};
RtReport rt_setup(bool lock_memory, int priority, int cpu);
// Start-up, before any other thread is created: malloc set for locked memory (one arena, no trim,
// no mmap'd chunks). rt_setup() also does it, for callers that have no threads.
void prepare_process_memory() noexcept;

}  // namespace acequia::runtime
