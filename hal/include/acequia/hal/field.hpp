#pragma once
// The field HAL: level sensors from one backend, gate actuators from another (sensors always on
// Modbus, gates on CAN or Modbus), as one `Hal` for the loop.
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "acequia/hal/backend.hpp"
#include "acequia/hal/can_bus.hpp"
#include "acequia/hal/can_gates.hpp"
#include "acequia/hal/hal.hpp"
#include "acequia/hal/modbus_io.hpp"
#include "acequia/hal/modbus_link.hpp"

namespace acequia::hal {

// The field HAL as the configuration describes it: level sensors on a Modbus link, gate actuators
// on CAN or on Modbus (on the sensors' link when the endpoint is the same: one poller per line).
struct FieldHalConfig {
  int n_pools = 0, n_gates = 0;
  ModbusLinkConfig sensors{};  // the sensors' link (and the gates', when they share it)
  bool gates_on_modbus = false;
  bool gates_share_sensor_link = false;
  ModbusLinkConfig gates_modbus{};  // the gates' own link (on Modbus, not shared)
  CanGatesConfig gates_can{};       // gates on CAN
  std::string can_interface;
  // Tests replace the transports; the defaults open libmodbus and SocketCAN.
  std::function<std::unique_ptr<ModbusIo>(const ModbusEndpoint&)> make_modbus_io;
  std::function<std::unique_ptr<CanPort>(const std::string& ifname, const std::vector<std::uint32_t>& ids,
                                         std::string* err)>
      open_can;
};

// The loop's Hal over field devices. Two ways to make one:
//  - from a FieldHalConfig: it owns its links and CAN backend and has the whole lifecycle
//    (on_configure opens the buses and starts the I/O threads; on_activate waits for a good sample
//    from every device; on_deactivate halts every gate and waits until the halts have gone out;
//    on_shutdown stops the threads);
//  - over backends someone else owns and drives (tests and benchmarks that step them by hand).
// read_inputs/write_outputs/enter_safe_state are RT-safe either way: no bus access, no lock.
class FieldHal final : public Hal {
 public:
  explicit FieldHal(FieldHalConfig cfg);
  FieldHal(int n_pools, int n_gates, LevelSource& levels, GateBackend& gates,
           std::int64_t (*clock)() noexcept);
  ~FieldHal() override;
  FieldHal(const FieldHal&) = delete;
  FieldHal& operator=(const FieldHal&) = delete;

  bool on_configure(std::string* err) override;
  bool on_activate(double timeout_s, std::string* err) override;
  bool on_deactivate(double timeout_s, std::string* err) override;
  void on_shutdown() noexcept override;
  [[nodiscard]] std::vector<DeviceDiagnostic> diagnostics() const override;
  void set_clock(const LoopClock* clock) noexcept override { loop_clock_ = clock; }

  [[nodiscard]] int n_pools() const noexcept override { return n_pools_; }
  [[nodiscard]] int n_gates() const noexcept override { return n_gates_; }
  [[nodiscard]] Status read_inputs(InputFrame& in) noexcept override;
  [[nodiscard]] Status write_outputs(const OutputFrame& out) noexcept override;
  void enter_safe_state() noexcept override {
    if (gates_ != nullptr) gates_->halt_all();
  }
  [[nodiscard]] Health health() const noexcept override { return health_; }
  bool wait_for_gates(double timeout_s, std::string* missing) override;

 private:
  [[nodiscard]] std::int64_t to_loop(std::int64_t stamp) const noexcept {
    if (stamp <= 0) return 0;
    return loop_clock_ != nullptr ? loop_clock_->to_loop_ns(stamp) : 1 + stamp;
  }
  bool wait_ready(double timeout_s, bool gates_only, std::string* missing);
  [[nodiscard]] std::string sensor_name(int p) const;
  [[nodiscard]] std::string gate_name(int g) const;
  FieldHalConfig cfg_{};
  bool owning_ = false, configured_ = false;
  std::vector<std::unique_ptr<ModbusLink>> links_;
  ModbusLink* sensor_link_ = nullptr;
  ModbusLink* gate_link_ = nullptr;
  std::unique_ptr<CanGates> can_;
  int n_pools_ = 0, n_gates_ = 0;
  LevelSource* levels_ = nullptr;
  GateBackend* gates_ = nullptr;
  std::int64_t (*clock_)() noexcept = nullptr;
  const LoopClock* loop_clock_ = nullptr;
  Health health_{};
};

}  // namespace acequia::hal
