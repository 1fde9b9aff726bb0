#pragma once
// Gate actuators on CAN (CANopen-style, byte layouts in codec.hpp), served by an I/O thread that
// owns the bus: it drains received frames, consumes the actuators' heartbeats, sends the
// controller's own heartbeat and the commands the loop left in the seqlocks, and checks each
// command's echo. The loop reads the latest gate states from seqlocks and never touches the bus.
//
// Quality of gate i: bad while the bus is off or recovering, before its state has been (re)read,
// when its heartbeat is older than heartbeat_timeout_s or its status older than
// status_timeout_s, and when it is not operational; uncertain when it has not echoed the latest
// command sequence within echo_timeout_s.
// Bus-off (an error frame from the controller driver): stop commanding, mark every gate bad;
// resume only after the bus is back (a `restarted` error frame or traffic again) and every gate's
// status has been received afresh. The actuators stop on their own when the controller's
// heartbeat is missing (their loss-of-signal action), so a silent bus is a stopped canal.
#include <array>
#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include "acequia/control/index.hpp"

#include "acequia/hal/backend.hpp"
#include "acequia/hal/can_bus.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/hal/command_box.hpp"
#include "acequia/hal/seqlock.hpp"
#include "acequia/hal/thread.hpp"

namespace acequia::hal {

struct CanGatesConfig {
  std::string interface = "can0";
  int n_gates = 0;
  std::array<int, kMaxGates> node{};  // CANopen node ids, 1..127
  int controller_node = 100;          // our own heartbeat: 0x700 + controller_node
  double heartbeat_period_s = 0.2;
  double heartbeat_timeout_s = 0.6;
  double status_timeout_s = 0.5;
  double command_refresh_s = 0.1;  // a command is re-sent at least this often
  double echo_timeout_s = 0.5;
  double nmt_retry_s = 1.0;  // NMT start again to a node that is not operational
  // After a bus-off, commanding resumes when every gate has been re-read, or after this long
  // with the gates that have not reported still bad (one dead node must not hold the bus).
  double recovery_timeout_s = 2.0;
  // As in ModbusLink: once the loop has commanded, no heartbeat and no command refresh when the
  // loop has not called command() for this long (the actuators' loss-of-signal stop). 0: off.
  double loop_timeout_s = 0.0;
  // Commissioning: listen only. No NMT start, no heartbeat, no command ever; a node's quality
  // does not require it to be operational.
  bool listen_only = false;
  std::array<double, kMaxGates> gate_min_m{}, gate_max_m{};
};

struct CanBusHealth {
  std::uint64_t bus_off = 0, restarted = 0, warnings = 0, passive = 0, other_errors = 0;
  std::uint64_t unknown_frames = 0, tx_rejected = 0;
  std::uint64_t link_down = 0;  // the interface gone or down (socket reopened)
  bool up = false;
};

class CanGates final : public GateBackend {
 public:
  CanGates(const CanGatesConfig& cfg, std::unique_ptr<CanPort> port);
  ~CanGates() override { stop(); }
  CanGates(const CanGates&) = delete;
  CanGates& operator=(const CanGates&) = delete;
  // Opens nothing (the port is open); NMT start to every node, then the I/O thread (tests that
  // drive step() themselves pass thread = false).
  void start(std::int64_t now_ns, bool thread = true);
  void stop();
  // One cycle of the I/O thread (tests drive it with a fake port and clock).
  void step(std::int64_t now_ns) noexcept;

  [[nodiscard]] GateSample gate(int i, std::int64_t now_ns) const noexcept override;
  bool command(int i, const GateCommand& c) noexcept override;
  void halt_all() noexcept override;
  void loop_alive(std::int64_t now_ns) noexcept override { cmds_.seen(now_ns); }
  // Non-RT (shutdown, safe-stop): waits until every command handed over has been sent.
  bool wait_sent(double timeout_s) const;

  [[nodiscard]] DeviceHealth gate_health(int i) const noexcept { return gh_[us(i)].load(); }
  [[nodiscard]] CanBusHealth bus_health() const noexcept;

 private:
  enum class BusState : std::uint8_t { kUp, kBusOff, kRecovering };
  struct Published {
    GateSample s{};
    std::int64_t status_ns = -1, heartbeat_ns = -1;
    bool bus_ok = false, reread = false, operational = false, echo_ok = true;
  };
  struct Track {  // I/O thread only
    Published p{};
    std::uint8_t seq = 0;
    std::uint64_t sent_gen = 0;
    std::int64_t sent_ns = -1, seq_ns = -1, nmt_ns = -1;  // seq_ns: the oldest un-echoed sequence
    bool echo_counted = false;
  };
  void on_frame(const codec::Frame& f, std::int64_t now_ns) noexcept;
  void on_error(const codec::BusErrors& e, std::int64_t now_ns) noexcept;
  void send_nmt_start(int g, std::int64_t now_ns) noexcept;
  void run();

  CanGatesConfig cfg_;
  std::unique_ptr<CanPort> port_;
  std::array<int, 128> gate_of_node_{};
  std::array<Seqlock<Published>, kMaxGates> pub_{};
  CommandBox cmds_;
  std::int64_t recover_ns_ = -1, reopen_ns_ = -1;
  std::atomic<std::uint64_t> link_down_{0};
  std::array<Track, kMaxGates> tr_{};  // I/O thread side
  std::array<AtomicHealth, kMaxGates> gh_{};
  BusState bus_ = BusState::kUp;
  std::int64_t hb_ns_ = -1;
  std::atomic<bool> up_{true};
  std::atomic<std::uint64_t> bus_off_{0}, restarted_{0}, warnings_{0}, passive_{0}, other_{0}, unknown_{0},
      tx_rejected_{0};
  std::atomic<bool> stop_{false};
  Thread th_;
};

}  // namespace acequia::hal
