#pragma once
// The SCADA-facing Modbus TCP server (docs/SCADA.md is the register map and the rules). A non-RT
// thread of its own: it reads the loop's seqlock snapshot to answer reads and submits validated
// operator commands to the loop's command ring for writes, so the loop never waits on it; a write is
// answered once the loop has applied it and the state keeper has made it durable (the other clients
// are served meanwhile), so an answered write survives a crash. Off by
// default; binds only to the configured IPv4 address; every request's unit id is checked; writes
// are refused unless enabled and the written register's item is in the allowlist.
#include <array>
#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/hal/modbus_server.hpp"
#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/spsc.hpp"
#include "acequia/runtime/snapshot_bus.hpp"
#include "acequia/runtime/state_keeper.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

struct Loaded;

struct ScadaConfig {
  bool enabled = false;
  std::string bind = "127.0.0.1";  // an IPv4 address literal ("0.0.0.0": every interface)
  int port = 502;
  int unit_id = 1;  // 1..247; requests for any other unit get exception 0x0B
  bool writes_enabled = false;
  std::vector<std::string> allowlist;  // writable items: setpoint.N, mode.N, manual.N, mode.box, ack, rearm
  int max_clients = 4;                 // at the limit: hal::mb::admit_connection (docs/SCADA.md)
  int max_clients_per_peer = 2;        // connections one IP address may hold
  double evict_idle_after_s = 10.0;    // at max_clients only a connection idle this long makes room
  double idle_timeout_s = 60.0;        // a client silent this long is disconnected
};

// A writable item of the holding-register map.
enum class ScadaItemKind : std::uint8_t { kBoxMode, kAck, kRearm, kSetpoint, kGateMode, kManual };
struct ScadaItem {
  ScadaItemKind kind = ScadaItemKind::kAck;
  int index = -1;  // pool or gate (0-based); -1 for box-wide items
};
// Parses an allowlist name ("setpoint.1" is pool 1); false (and why) if unknown for this site.
bool parse_scada_item(std::string_view name, int n_pools, int n_gates, ScadaItem* out, std::string* why);

// The register map (PDU addresses, 0-based; mbpoll's -r is 1-based: address + 1). 32-bit values
// span two registers, high word first.
namespace scada_map {
inline constexpr int kMapVersion = 1;
// Input registers (FC 4).
inline constexpr int kIrPoolBase = 100, kIrGateBase = 300, kIrStride = 20;
inline constexpr int kIrSize = kIrGateBase + kIrStride * control::kMaxGates;
// Holding registers (FC 3 read, FC 6 / FC 16 write).
inline constexpr int kHrBoxMode = 0, kHrAck = 1, kHrRearm = 2;
inline constexpr int kHrSetpointBase = 100;  // 2 registers per pool (float, m)
inline constexpr int kHrGateModeBase = 200;  // 1 register per gate (mode code)
inline constexpr int kHrManualBase = 300;    // 2 registers per gate (float, m)
inline constexpr int kHrSize = kHrManualBase + 2 * control::kMaxGates;
}  // namespace scada_map

// The SCADA register map as a request handler (docs/SCADA.md is this, in words): reads are answered
// from the latest snapshot, writes are checked (enabled, allowlisted, whole floats, the loop's
// command rules) and queued all or nothing through `submit`. A pure object, no I/O: the server
// calls it for every request, and so do the tests and the fuzzer.
class ScadaMap {
 public:
  using Submit = std::function<bool(const loop::Command* c, std::size_t n)>;  // all or none
  using Log = std::function<void(int level, const std::string& line)>;        // 2 info, 3 warn
  ScadaMap(const control::PlantModel& site, const loop::LoopConfig& loop_cfg, const ScadaConfig& cfg,
           Submit submit, Log log);
  // The latest snapshot and whether the loop is alive (its tick advanced recently).
  void set_snapshot(const loop::Snapshot& s, bool alive, std::size_t clients);
  // One request PDU (function code first) for `unit` from `peer`; returns the response PDU's
  // length in out (room for hal::mb::kMaxPdu bytes; 0 never: every request is answered).
  std::size_t handle(std::uint8_t unit, const std::uint8_t* pdu, std::size_t n, std::uint8_t* out,
                     const std::string& peer);
  [[nodiscard]] std::uint64_t accepted() const noexcept { return accepted_; }
  [[nodiscard]] std::uint64_t refused() const noexcept { return refused_; }
  // The ids of the commands the last handle() queued (a write), once: the server answers that
  // write only when the loop has applied them and they are durable. False: the last request
  // queued nothing.
  bool take_submitted(std::vector<std::uint32_t>* ids, std::vector<std::string>* what);

 private:
  struct HrReg {
    bool used = false;     // part of an item (else reserved)
    bool present = false;  // the pool or gate exists on this site
    ScadaItem item;
    int word = 0, width = 1;  // which register of the item, and how many it has
  };
  void fill();
  std::uint8_t check_write(int addr, const std::uint16_t* v, int n, const std::string& peer);
  std::uint8_t refuse(const std::string& peer, std::uint8_t code, const std::string& why);
  const control::PlantModel& site_;
  loop::LoopConfig loop_;
  ScadaConfig cfg_;
  Submit submit_;
  Log log_;
  std::array<HrReg, scada_map::kHrSize> hr_map_{};
  std::vector<ScadaItem> allowed_;
  std::array<std::uint16_t, scada_map::kIrSize> ir_{};
  std::array<std::uint16_t, scada_map::kHrSize> hr_{};
  loop::Snapshot snap_{};
  bool have_snap_ = false, alive_ = false;
  std::size_t clients_ = 0;
  std::uint32_t next_id_;
  std::uint64_t accepted_ = 0, refused_ = 0;
  std::vector<std::uint32_t> submitted_;
  std::vector<std::string> submitted_what_;
  std::int64_t refuse_window_ns_ = 0;
  int refuse_logged_ = 0;
  std::uint64_t refuse_suppressed_ = 0;
};

class ScadaServer {
 public:
  // keeper: a write is answered once what it changed is durable (nullptr: once applied).
  ScadaServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
              std::shared_ptr<spdlog::logger> log, StateKeeper* keeper = nullptr);
  ~ScadaServer();
  ScadaServer(const ScadaServer&) = delete;
  ScadaServer& operator=(const ScadaServer&) = delete;
  // Binds and listens (a clear error if the address cannot be had), then serves on its own thread.
  bool start(std::string* err);
  void stop();

 private:
  void run();
  void refresh();
  std::size_t resume(std::uint64_t ticket, std::uint8_t* out);
  // A write waiting for the loop's verdict on its commands, then for the keeper.
  struct Pending {
    std::vector<std::uint32_t> ids;
    std::vector<std::string> what;                      // each command, for the log
    std::array<std::uint8_t, hal::mb::kMaxPdu> echo{};  // the normal answer, sent once durable
    std::size_t echo_len = 0;
    std::uint8_t fc = 0;
    std::uint64_t need_gen = 0;  // 0: the loop has not applied every command yet
    std::int64_t deadline_ns = 0;
    std::string peer;
  };
  const Loaded& box_;
  loop::ControlLoop& lp_;
  const SnapshotBus& bus_;
  std::shared_ptr<spdlog::logger> log_;
  StateKeeper* keeper_ = nullptr;
  std::unique_ptr<ScadaMap> map_;
  std::map<std::uint64_t, Pending> pending_;
  hal::mb::ModbusTcpServer tcp_;
  loop::Snapshot tmp_{};
  std::uint64_t last_tick_ = ~0ULL;
  std::int64_t last_change_ns_ = 0;
  std::uint32_t last_checked_id_ = 0;
  double stall_s_ = 1.0;
  std::atomic<bool> stop_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
