#include "acequia/hal/modbus_levels.hpp"

#include <modbus/modbus.h>
#include <time.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstring>

namespace acequia::hal {
namespace {
std::int64_t mono_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000LL + ts.tv_nsec;
}
void to_timeout(double s, std::uint32_t* sec, std::uint32_t* usec) {
  *sec = static_cast<std::uint32_t>(s);
  *usec = static_cast<std::uint32_t>((s - std::floor(s)) * 1e6);
}
}  // namespace

void ModbusLevels::start() {
  th_ = std::thread([this] { run(); });
}

void ModbusLevels::stop() {
  stop_ = true;
  if (th_.joinable()) th_.join();
}

LevelSample ModbusLevels::latest(int i) const noexcept {
  const Slot& s = slots_[static_cast<std::size_t>(i)];
  LevelSample out;
  for (int attempt = 0; attempt < 16; ++attempt) {
    const std::uint64_t a = s.seq.load(std::memory_order_acquire);
    if (a & 1U) continue;
    const std::uint64_t bits = s.level_bits.load(std::memory_order_relaxed);
    std::memcpy(&out.level_m, &bits, sizeof bits);
    out.stamp_ns = s.stamp_ns.load(std::memory_order_relaxed);
    out.counter = s.counter.load(std::memory_order_relaxed);
    out.quality = static_cast<Quality>(s.quality.load(std::memory_order_relaxed));
    std::atomic_thread_fence(std::memory_order_acquire);
    if (s.seq.load(std::memory_order_relaxed) == a) return out;
  }
  out.quality = Quality::kUncertain;  // a writer kept writing: use nothing from this read
  return out;
}

SensorHealth ModbusLevels::health(int i) const noexcept {
  const Slot& s = slots_[static_cast<std::size_t>(i)];
  return SensorHealth{s.ok.load(), s.errors.load(), s.exceptions.load(), s.timeouts.load(),
                      s.reconnects.load()};
}

void ModbusLevels::run() {
  modbus_t* ctx = nullptr;
  double backoff = 0.1;
  auto publish = [this](int i, double level, std::uint32_t counter, Quality q) {
    Slot& s = slots_[static_cast<std::size_t>(i)];
    const std::uint64_t seq = s.seq.load(std::memory_order_relaxed);
    s.seq.store(seq + 1, std::memory_order_relaxed);
    std::atomic_thread_fence(std::memory_order_release);
    std::uint64_t bits = 0;
    std::memcpy(&bits, &level, sizeof bits);
    s.level_bits.store(bits, std::memory_order_relaxed);
    s.stamp_ns.store(mono_ns(), std::memory_order_relaxed);
    s.counter.store(counter, std::memory_order_relaxed);
    s.quality.store(static_cast<std::uint8_t>(q), std::memory_order_relaxed);
    s.seq.store(seq + 2, std::memory_order_release);
  };
  while (!stop_) {
    if (ctx == nullptr) {
      ctx = modbus_new_tcp(cfg_.host.c_str(), cfg_.port);
      std::uint32_t sec = 0, usec = 0;
      to_timeout(cfg_.response_timeout_s, &sec, &usec);
      if (ctx != nullptr) modbus_set_response_timeout(ctx, sec, usec);
      if (ctx == nullptr || modbus_connect(ctx) != 0) {
        if (ctx != nullptr) modbus_free(ctx);
        ctx = nullptr;
        for (int i = 0; i < cfg_.n_sensors; ++i) slots_[static_cast<std::size_t>(i)].reconnects.fetch_add(1);
        std::this_thread::sleep_for(std::chrono::duration<double>(backoff));
        backoff = std::min(backoff * 2.0, cfg_.reconnect_max_backoff_s);
        continue;
      }
      backoff = 0.1;
    }
    bool link_lost = false;
    for (int i = 0; i < cfg_.n_sensors && !stop_; ++i) {
      Slot& s = slots_[static_cast<std::size_t>(i)];
      modbus_set_slave(ctx, cfg_.unit_id[static_cast<std::size_t>(i)]);
      std::uint16_t regs[4] = {0, 0, 0, 0};
      int rc = -1;
      for (int attempt = 0; attempt <= cfg_.retries && rc != 4; ++attempt) {
        rc = modbus_read_input_registers(ctx, 0, 4, regs);
        if (rc == 4) break;
        const int e = errno;
        if (e == ETIMEDOUT) {
          s.timeouts.fetch_add(1);
          modbus_flush(ctx);  // a late reply must not be taken for the next request's
        } else if (e >= MODBUS_ENOBASE && e < MODBUS_ENOBASE + 20) {
          s.exceptions.fetch_add(1);  // the device answered with a Modbus exception
        } else {
          s.errors.fetch_add(1);
          if (e == ECONNRESET || e == EPIPE || e == EBADF || e == ECONNREFUSED) link_lost = true;
        }
        if (link_lost) break;
      }
      if (rc == 4) {
        s.ok.fetch_add(1);
        const float lv = codec::get_f32(regs, cfg_.word_order);
        const bool fault = (regs[2] & 0x3U) != 0;
        publish(i, static_cast<double>(lv), regs[3], fault ? Quality::kBad : Quality::kGood);
      }
      if (link_lost) break;
    }
    if (link_lost) {
      modbus_close(ctx);
      modbus_free(ctx);
      ctx = nullptr;
      continue;
    }
    std::this_thread::sleep_for(std::chrono::duration<double>(cfg_.poll_period_s));
  }
  if (ctx != nullptr) {
    modbus_close(ctx);
    modbus_free(ctx);
  }
}

}  // namespace acequia::hal
