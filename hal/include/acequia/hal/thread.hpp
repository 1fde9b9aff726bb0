#pragma once
// Threads with an explicit stack size and a name (visible in top -H, ps -L and gdb). std::thread
// takes the default 8 MiB stack, and mlockall(MCL_FUTURE) would pin every page of it that is ever
// touched; each of acequia's threads says how much it needs instead. Start-up code only.
#include <pthread.h>

#include <cstddef>
#include <functional>
#include <string>

namespace acequia::hal {

// Stack sizes: the non-RT service threads format text and call libmodbus/spdlog/fmt, nothing
// recursive; 256 KiB leaves a wide margin over what they use (measured in docs/SAFETY.md).
inline constexpr std::size_t kServiceStackBytes = 256U << 10;

class Thread {
 public:
  Thread() = default;
  ~Thread();
  Thread(const Thread&) = delete;
  Thread& operator=(const Thread&) = delete;
  // Starts fn on a new thread with the given stack size (rounded up to the page size) and name
  // (at most 15 characters are kept). False (and *err) if the thread could not be created.
  bool start(const char* name, std::size_t stack_bytes, std::function<void()> fn, std::string* err = nullptr);
  void join();
  [[nodiscard]] bool joinable() const noexcept { return started_; }

 private:
  static void* trampoline(void* self);
  pthread_t tid_{};
  bool started_ = false;
  std::function<void()> fn_;
  std::string name_;
};

}  // namespace acequia::hal
