#pragma once
// Single-producer single-consumer ring of trivially copyable items: fixed capacity, no allocation,
// never blocks. A full ring drops the new item and counts it (the producer is the RT loop, which
// must never wait for a logger).
#include <array>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <type_traits>

#include "acequia/hal/seqlock.hpp"

namespace acequia::loop {

template <typename T, std::size_t N>
class SpscRing {
  static_assert(std::is_trivially_copyable_v<T>);
  static_assert((N & (N - 1)) == 0, "capacity must be a power of two");

 public:
  // Producer side. RT-safe.
  bool push(const T& v) noexcept {
    const std::size_t h = head_.load(std::memory_order_relaxed);
    const std::size_t t = tail_.load(std::memory_order_acquire);
    if (h - t == N) {
      dropped_.fetch_add(1, std::memory_order_relaxed);
      return false;
    }
    buf_[h & (N - 1)] = v;
    head_.store(h + 1, std::memory_order_release);
    return true;
  }
  // Consumer side.
  bool pop(T* out) noexcept {
    const std::size_t t = tail_.load(std::memory_order_relaxed);
    const std::size_t h = head_.load(std::memory_order_acquire);
    if (t == h) return false;
    *out = buf_[t & (N - 1)];
    tail_.store(t + 1, std::memory_order_release);
    return true;
  }
  [[nodiscard]] std::uint64_t dropped() const noexcept { return dropped_.load(std::memory_order_relaxed); }
  // Producer side: slots certainly free now (the consumer can only free more).
  [[nodiscard]] std::size_t free_slots() const noexcept {
    return N - (head_.load(std::memory_order_relaxed) - tail_.load(std::memory_order_acquire));
  }

 private:
  std::array<T, N> buf_{};
  alignas(64) std::atomic<std::size_t> head_{0};
  alignas(64) std::atomic<std::size_t> tail_{0};
  std::atomic<std::uint64_t> dropped_{0};
};

// Seqlock snapshot: one writer publishes, readers copy without blocking it (hal/seqlock.hpp).
template <typename T>
using Seqlock = hal::Seqlock<T>;

}  // namespace acequia::loop
