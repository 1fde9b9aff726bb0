#pragma once
// Level sensors over Modbus TCP (libmodbus), polled on an I/O thread of their own. The loop never
// waits on the bus: it takes the latest stamped sample of each sensor from a seqlock-like
// double buffer (`latest()`, RT-safe). Per sensor i (unit id from the config, 10+i on the
// PAC-UPC bench): input registers 0-1 level [m] float32 (word order configurable, high first by
// default), IR 2 status (bit 0 sensor fault, bit 1 out of range), IR 3 measurement counter.
// Bounded retries, flush after a failure, reconnect with backoff, per-sensor health counters.
#include <array>
#include <atomic>
#include <cstdint>
#include <string>
#include <thread>

#include "acequia/hal/codec.hpp"
#include "acequia/hal/hal.hpp"

namespace acequia::hal {

struct ModbusLevelConfig {
  std::string host = "127.0.0.1";
  int port = 502;
  int n_sensors = 0;
  std::array<int, kMaxPools> unit_id{};
  codec::WordOrder word_order = codec::WordOrder::kHighFirst;
  double poll_period_s = 0.2;
  double response_timeout_s = 0.2;
  int retries = 2;
  double reconnect_max_backoff_s = 5.0;
};

struct SensorHealth {
  std::uint64_t ok = 0, errors = 0, exceptions = 0, timeouts = 0, reconnects = 0;
};

class ModbusLevels {
 public:
  explicit ModbusLevels(const ModbusLevelConfig& cfg) : cfg_(cfg) {}
  ~ModbusLevels() { stop(); }
  void start();
  void stop();
  // RT-safe: the latest sample of sensor i (quality kBad until one was read).
  [[nodiscard]] LevelSample latest(int i) const noexcept;
  [[nodiscard]] SensorHealth health(int i) const noexcept;

 private:
  void run();
  struct Slot {
    std::atomic<std::uint64_t> seq{0};
    std::atomic<std::uint64_t> level_bits{0};
    std::atomic<std::int64_t> stamp_ns{0};
    std::atomic<std::uint32_t> counter{0};
    std::atomic<std::uint8_t> quality{static_cast<std::uint8_t>(Quality::kBad)};
    std::atomic<std::uint64_t> ok{0}, errors{0}, exceptions{0}, timeouts{0}, reconnects{0};
  };
  ModbusLevelConfig cfg_;
  std::array<Slot, kMaxPools> slots_{};
  std::atomic<bool> stop_{false};
  std::thread th_;
};

}  // namespace acequia::hal
