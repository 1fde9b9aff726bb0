#pragma once
// One Modbus link (a TCP connection or an RS-485 line) polled by an I/O thread of its own: level
// sensors and/or gate actuators on it, as the configuration says. The loop never waits on the bus:
// it reads each device's latest stamped sample from a seqlock and leaves gate commands in another;
// the thread writes them on its next cycle. Register maps are data: a device profile per kind
// (hal/device_profile.hpp; deploy/devices/*.toml), by default acequia's own:
//   level sensor: IR 0-1 level [m] float32, IR 2 status (bit 0 sensor fault, bit 1 out of range),
//     IR 3 measurement counter
//   gate actuator: HR 0-1 target [m] float32, HR 2 control word (bit 0 enable, bit 1 halt, bit 7
//     fault reset); IR 0-1 actual opening float32, IR 2 status word (bits as on CAN), IR 3 echo
//     counter (+1 per accepted command write)
// A reading that decodes to an absurd value (a wrong word order or scale) is a bad value, never a
// good one, and the device's diagnostics say what to check.
// Every reply is checked whole before a value is used (unit id, function, transaction id, protocol
// id, MBAP length, byte count, FC 16 echo; hal/modbus_reply.hpp); a refused one is counted per kind.
// Per request: bounded retries, a flush after a timeout or a malformed reply, no retry of an
// exception (the device has answered); a lost link is closed and reconnected with exponential
// backoff. Quality: bad until a first good reading, with fault bits or unusable values, and once
// the last good exchange is older than bad_after_s; uncertain past uncertain_after_s or when an
// actuator did not acknowledge a command.
#include <array>
#include <atomic>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include "acequia/control/index.hpp"

#include "acequia/hal/backend.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/hal/command_box.hpp"
#include "acequia/hal/device_profile.hpp"
#include "acequia/hal/modbus_io.hpp"
#include "acequia/hal/seqlock.hpp"
#include "acequia/hal/thread.hpp"

namespace acequia::hal {

// How one Modbus link is polled: the one definition of these settings and their defaults (the box
// configuration's [hal.sensors] / [hal.gates] are read into it: runtime::ModbusSide).
struct ModbusPolling {
  ModbusEndpoint endpoint{};
  codec::WordOrder word_order = codec::WordOrder::kHighFirst;
  double poll_period_s = 0.2;
  int retries = 1;
  double reconnect_max_backoff_s = 5.0;
  double uncertain_after_s = 1.0;
  double bad_after_s = 3.0;
};

struct ModbusLinkConfig : ModbusPolling {
  int n_sensors = 0;
  std::array<int, kMaxPools> sensor_unit{};
  int n_gates = 0;
  std::array<int, kMaxGates> gate_unit{};
  std::array<double, kMaxGates> gate_min_m{}, gate_max_m{};      // plausible openings (site limits)
  std::array<double, kMaxPools> sensor_min_m{}, sensor_max_m{};  // the sensors' ranges (site)
  SensorProfile sensor_profile{};
  GateProfile gate_profile{};
  // A TCP link whose every request timed out for this many cycles in a row is reconnected (a
  // gateway or firewall that silently dropped the connection never resets it).
  int dead_cycles_reconnect = 3;
  // The loop's own liveness: once the loop has commanded, the I/O thread stops rewriting the
  // gates' commands when the loop has not called command() for this long, so the actuators'
  // loss-of-signal stop acts on a hung loop too. 0: off.
  double loop_timeout_s = 0.0;
};

class ModbusLink final : public LevelSource, public GateBackend {
 public:
  ModbusLink(const ModbusLinkConfig& cfg, std::unique_ptr<ModbusIo> io);
  ~ModbusLink() override { stop(); }
  ModbusLink(const ModbusLink&) = delete;
  ModbusLink& operator=(const ModbusLink&) = delete;
  void start();  // the I/O thread
  void stop();
  // One cycle of the I/O thread (tests drive it directly with a fake ModbusIo and a fake clock):
  // connect if due, write pending gate commands, read every device.
  void poll_once(std::int64_t now_ns);

  // LevelSource / GateBackend: RT-safe.
  [[nodiscard]] LevelSample level(int i, std::int64_t now_ns) const noexcept override;
  [[nodiscard]] GateSample gate(int i, std::int64_t now_ns) const noexcept override;
  bool command(int i, const GateCommand& c) noexcept override;
  void halt_all() noexcept override;
  void loop_alive(std::int64_t now_ns) noexcept override { cmds_.seen(now_ns); }
  // Non-RT (shutdown, safe-stop): waits until every command handed over has been written (or the
  // link is down, or the timeout passes). True if all were written.
  bool wait_written(double timeout_s) const;

  [[nodiscard]] DeviceHealth sensor_health(int i) const noexcept { return sh_[us(i)].load(); }
  [[nodiscard]] DeviceHealth gate_health(int i) const noexcept { return gh_[us(i)].load(); }
  // Failed connection attempts plus links lost.
  [[nodiscard]] std::uint64_t reconnects() const noexcept { return reconnects_.load(); }
  [[nodiscard]] bool connected() const noexcept { return connected_.load(); }
  // Connections lost (after having been up), and how long the last outage that ended lasted.
  [[nodiscard]] std::uint64_t losses() const noexcept { return losses_.load(); }
  [[nodiscard]] double last_outage_s() const noexcept { return last_outage_s_.load(); }
  [[nodiscard]] const ModbusLinkConfig& config() const noexcept { return cfg_; }
  // Replies refused, per check that refused them (indexed by ReplyCheck; hal/modbus_reply.hpp).
  [[nodiscard]] std::array<std::uint64_t, kReplyCheckKinds> reply_refusals() const noexcept;
  [[nodiscard]] std::string last_error() const;  // for logs (non-RT)
  // What is wrong with a device's readings, for the operator ("level 1 reads -1.08e8 m: check
  // word_order"); empty while its readings are usable. Non-RT.
  [[nodiscard]] std::string sensor_problem(int i) const;
  [[nodiscard]] std::string gate_problem(int i) const;

 private:
  struct GateRead {
    GateSample s{};
    std::int64_t good_ns = 0;
  };
  struct LevelRead {
    LevelSample s{};
    std::int64_t good_ns = 0;
  };
  // Returns kOk or the last error after the retries; counts into h.
  // `sent_mono`: when the attempt that was answered went out (the device measured no earlier).
  MbError request(bool write, int unit, int addr, int n, std::uint16_t* regs, AtomicHealth& h,
                  std::int64_t* sent_mono = nullptr, bool input = true);
  void run();
  // Reads the registers a device's fields need (its input and holding spans); stamps the first
  // request. kOk or the last error.
  template <class Profile>
  MbError read_device(int unit, const Profile& p, std::uint16_t* ir, std::uint16_t* hr, AtomicHealth& h,
                      std::int64_t* sent);
  MbError write_gate(int g, const BusCommand& c);
  void set_problem(std::string* slot, std::string text);
  // poll_once's parts, in its order. One cycle's state (clock, asked/answered, link lost) is a Cycle.
  struct Cycle;
  // Connects if the backoff allows; false while the link stays down.
  bool connect_if_due(std::int64_t now_ns);
  // Gate g's pending command, if any (a hung loop's only until written); a lost link sets cy.lost.
  void write_pending(int g, Cycle& cy);
  // Gate g's state and sensor p's level: read, checked, published (a lost link sets cy.lost).
  void read_gate(int g, Cycle& cy);
  void read_sensor(int p, Cycle& cy);

  ModbusLinkConfig cfg_;
  std::unique_ptr<ModbusIo> io_;
  std::array<Seqlock<LevelRead>, kMaxPools> levels_{};
  std::array<Seqlock<GateRead>, kMaxGates> gates_{};
  CommandBox cmds_;
  int dead_cycles_ = 0;
  std::array<AtomicHealth, kMaxPools> sh_{};
  std::array<AtomicHealth, kMaxGates> gh_{};
  // I/O thread side
  std::array<std::uint16_t, kMaxGates> echo_ref_{};
  std::array<bool, kMaxGates> echo_pending_{}, echo_missed_{}, have_echo_{};
  std::array<LevelSample, kMaxPools> level_last_{};
  std::array<GateSample, kMaxGates> gate_last_{};
  std::int64_t next_connect_ns_ = 0;
  double backoff_s_ = 0.1;
  std::atomic<bool> connected_{false};
  std::atomic<std::uint64_t> reconnects_{0};
  std::atomic<std::uint64_t> losses_{0};
  std::array<std::atomic<std::uint64_t>, kReplyCheckKinds> refusals_{};
  std::atomic<double> last_outage_s_{-1.0};
  std::int64_t lost_at_ns_ = -1;  // I/O thread: when the connection was last lost (-1: up, or never)
  mutable std::mutex err_mu_;     // non-RT: the I/O thread and log readers only
  std::string err_;
  std::array<std::string, kMaxPools> sensor_problem_;
  std::array<std::string, kMaxGates> gate_problem_;
  std::array<std::uint32_t, kMaxPools> synth_counter_{};  // sensors without a counter register
  std::atomic<bool> stop_{false};
  Thread th_;
};

}  // namespace acequia::hal
