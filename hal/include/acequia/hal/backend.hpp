#pragma once
// The field HAL's building blocks. A `LevelSource` gives the latest stamped sample of each level
// sensor, a `GateBackend` the latest state of each gate actuator and takes its commands; the
// backends (Modbus, CAN) do their bus work on I/O threads of their own and meet the loop only
// through seqlocks, so every method here is RT-safe: no allocation, no lock, no wait on a bus.
// `FieldHal` (field.hpp) composes one of each into the loop's `Hal`.
#include <atomic>
#include <cstdint>

#include "acequia/hal/hal.hpp"

namespace acequia::hal {

// Per-device counters, readable from any thread.
struct DeviceHealth {
  std::uint64_t ok = 0;           // good replies / frames
  std::uint64_t timeouts = 0;     // no reply in time
  std::uint64_t exceptions = 0;   // Modbus exception replies
  std::uint64_t bad_replies = 0;  // malformed: wrong unit id, CRC, length, short or unknown frame
  std::uint64_t bad_values = 0;   // well-formed but unusable: NaN, out of range, fault bits
  std::uint64_t link_errors = 0;  // connection lost / bus off
  std::uint64_t echo_errors = 0;  // a command the actuator did not acknowledge
  std::uint64_t writes = 0, write_errors = 0;
};

struct AtomicHealth {
  std::atomic<std::uint64_t> ok{0}, timeouts{0}, exceptions{0}, bad_replies{0}, bad_values{0}, link_errors{0},
      echo_errors{0}, writes{0}, write_errors{0};
  [[nodiscard]] DeviceHealth load() const noexcept {
    return DeviceHealth{ok.load(),          timeouts.load(),   exceptions.load(),
                        bad_replies.load(), bad_values.load(), link_errors.load(),
                        echo_errors.load(), writes.load(),     write_errors.load()};
  }
  static void inc(std::atomic<std::uint64_t>& c) noexcept { c.fetch_add(1, std::memory_order_relaxed); }
};

// Quality from the age of the last good exchange with a device.
inline Quality age_quality(Quality q, std::int64_t age_ns, double uncertain_after_s,
                           double bad_after_s) noexcept {
  const double age = 1e-9 * static_cast<double>(age_ns);
  if (age > bad_after_s) return Quality::kBad;
  if (age > uncertain_after_s && q == Quality::kGood) return Quality::kUncertain;
  return q;
}

class LevelSource {
 public:
  virtual ~LevelSource() = default;
  // RT-safe. Sensor i (0-based); quality kBad until a first good reading.
  [[nodiscard]] virtual LevelSample level(int i, std::int64_t now_ns) const noexcept = 0;
};

class GateBackend {
 public:
  virtual ~GateBackend() = default;
  // RT-safe. Gate i (0-based).
  [[nodiscard]] virtual GateSample gate(int i, std::int64_t now_ns) const noexcept = 0;
  // RT-safe: hands the command to the I/O thread (sent on its next cycle). False if the backend
  // cannot command now (bus off, link down); the command is still kept as the latest.
  virtual bool command(int i, const GateCommand& c) noexcept = 0;
  // RT-safe: every actuator halts where it stands.
  virtual void halt_all() noexcept = 0;
  // RT-safe: the loop is alive at `now_ns` (monotonic); called once per write. Backends stop
  // keeping a hung loop's commands alive when this stops coming.
  virtual void loop_alive(std::int64_t now_ns) noexcept { (void)now_ns; }
};

}  // namespace acequia::hal
