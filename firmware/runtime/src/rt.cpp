#include "acequia/runtime/rt.hpp"

#include <fmt/format.h>
#include <malloc.h>
#include <pthread.h>
#include <sched.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "acequia/hal/clock.hpp"

namespace acequia::runtime {

std::int64_t mono_ns() noexcept {
  return hal::mono_ns();
}

double wall_unix_s() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_REALTIME, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

bool sleep_until_ns(std::int64_t t_ns) noexcept {
  timespec ts{};
  ts.tv_sec = static_cast<time_t>(t_ns / 1'000'000'000LL);
  ts.tv_nsec = static_cast<long>(t_ns % 1'000'000'000LL);
  // The raw system call: nothing preloaded (a time-faking or profiling library) can reinterpret
  // an absolute monotonic deadline.
  return syscall(SYS_clock_nanosleep, CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == 0;
}

namespace {
// Touch a stack region now so the loop never page-faults on its own stack.
[[gnu::noinline]] void prefault_stack() {
  volatile unsigned char buf[256 * 1024];
  for (std::size_t i = 0; i < sizeof(buf); i += 4096) buf[i] = 0;
}
}  // namespace

void prepare_process_memory() noexcept {
  // The usual real-time Linux set-up: one malloc arena (no 64 MiB reservation per thread, all of it
  // locked address space under MCL_FUTURE), memory never handed back (no trim, no mmap'd chunks),
  // so a free() in one place cannot make the next malloc fault. Settings made again are no-ops.
  mallopt(M_ARENA_MAX, 1);
  mallopt(M_TRIM_THRESHOLD, -1);
  mallopt(M_MMAP_MAX, 0);
}

RtReport rt_setup(bool lock_memory, int priority, int cpu) {
  RtReport r;
  if (lock_memory) {
    prepare_process_memory();
    // MCL_ONFAULT: lock what is used, not every page of every mapping. Without it mlockall pulls
    // in whole shared libraries (libstdc++, libc, ... about 14 MB resident for PAC-UPC, most of it
    // code the process never runs); with it a page is locked when first touched. What the loop
    // touches is touched before it starts (start-up reads, a first tick, the prefaulted stack
    // below), so the steady state does not fault. bench/footprint.sh prints the breakdown.
    if (mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0) {
      r.memory_locked = true;
    } else {
      r.warnings.push_back(
          fmt::format("mlockall failed ({}): memory may be paged out; run with CAP_IPC_LOCK or "
                      "LimitMEMLOCK=infinity",
                      std::strerror(errno)));
    }
  }
  prefault_stack();
  if (priority > 0) {
    sched_param sp{};
    sp.sched_priority = priority;
    const int e = pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
    if (e == 0) {
      r.fifo = true;
    } else {
      r.warnings.push_back(
          fmt::format("SCHED_FIFO priority {} refused ({}): the loop runs with normal scheduling; "
                      "grant CAP_SYS_NICE or LimitRTPRIO",
                      priority, std::strerror(e)));
    }
  }
  if (cpu >= 0) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(static_cast<std::size_t>(cpu), &set);
    const int e = pthread_setaffinity_np(pthread_self(), sizeof(set), &set);
    if (e == 0) {
      r.affinity = true;
    } else {
      r.warnings.push_back(fmt::format("CPU affinity to CPU {} refused ({})", cpu, std::strerror(e)));
    }
  }
  return r;
}

}  // namespace acequia::runtime
