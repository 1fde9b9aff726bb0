#pragma once
// Seqlock: one writer publishes a trivially copyable value, readers copy it without ever blocking
// the writer (and the writer never waits for them). Used between the loop and the non-RT threads
// (snapshot), and between the field-bus I/O threads and the loop (samples, commands).
#include <array>
#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <thread>
#include <type_traits>

namespace acequia::hal {

// Seqlock snapshot: one writer (the loop) publishes, readers copy without ever blocking the writer.
template <typename T>
class Seqlock {
  static_assert(std::is_trivially_copyable_v<T>);

 public:
  void publish(const T& v) noexcept {  // RT-safe
    const std::uint64_t s = seq_.load(std::memory_order_relaxed);
    seq_.store(s + 1, std::memory_order_relaxed);
    std::atomic_thread_fence(std::memory_order_release);
    copy_in(v);
    std::atomic_thread_fence(std::memory_order_release);
    seq_.store(s + 2, std::memory_order_relaxed);
  }
  // Returns false if no consistent copy could be had in a few tries (the writer kept writing).
  bool read(T* out) const noexcept {
    for (int attempt = 0; attempt < 64; ++attempt) {
      const std::uint64_t s0 = seq_.load(std::memory_order_acquire);
      if (s0 & 1U) continue;
      copy_out(out);
      std::atomic_thread_fence(std::memory_order_acquire);
      if (seq_.load(std::memory_order_relaxed) == s0) return s0 != 0;
    }
    return false;
  }
  // True once anything was published.
  [[nodiscard]] bool published() const noexcept { return seq_.load(std::memory_order_acquire) != 0; }
  // For readers that may wait (the non-RT threads: operator socket, SCADA, state keeper, logger,
  // notifier), never for the loop: read() again, pausing 50 us between tries, for up to max_wait.
  // A writer preempted in the middle of a publish leaves the sequence odd, and read() alone gives
  // up within a microsecond (seen under CPU load: `status` answered "no snapshot yet" to a running
  // controller). False only if nothing was ever published or no consistent copy came in max_wait.
  bool read_waiting(T* out, std::chrono::microseconds max_wait) const noexcept {
    const auto deadline = std::chrono::steady_clock::now() + max_wait;
    for (;;) {
      if (read(out)) return true;
      if (!published() || std::chrono::steady_clock::now() >= deadline) return false;
      std::this_thread::sleep_for(std::chrono::microseconds(50));
    }
  }

 protected:  // a test holds a publish open (test_runtime: SeqlockReader.*)
  // Word-wise relaxed atomic copies keep the data race defined.
  static constexpr std::size_t kWords = (sizeof(T) + 7) / 8;
  void copy_in(const T& v) noexcept {
    std::array<std::uint64_t, kWords> tmp{};
    __builtin_memcpy(tmp.data(), static_cast<const void*>(&v), sizeof(T));
    for (std::size_t i = 0; i < kWords; ++i) data_[i].store(tmp[i], std::memory_order_relaxed);
  }
  void copy_out(T* out) const noexcept {
    std::array<std::uint64_t, kWords> tmp{};
    for (std::size_t i = 0; i < kWords; ++i) tmp[i] = data_[i].load(std::memory_order_relaxed);
    __builtin_memcpy(static_cast<void*>(out), tmp.data(), sizeof(T));
  }
  std::atomic<std::uint64_t> seq_{0};
  std::array<std::atomic<std::uint64_t>, kWords> data_{};
};

}  // namespace acequia::hal
