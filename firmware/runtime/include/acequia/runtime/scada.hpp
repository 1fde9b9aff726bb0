#pragma once
// The SCADA-facing Modbus TCP server (docs/SCADA.md is the register map and the rules). A non-RT
// thread of its own: it reads the loop's seqlock snapshot to answer reads and submits validated
// operator commands to the loop's command ring for writes, so the loop never waits on it. Off by
// default; binds only to the configured IPv4 address; every request's unit id is checked; writes
// are refused unless enabled and the written register's item is in the allowlist.
#include <array>
#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/spsc.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

struct Loaded;
using SnapshotBus = loop::Seqlock<loop::Snapshot>;

struct ScadaConfig {
  bool enabled = false;
  std::string bind = "127.0.0.1";  // an IPv4 address literal ("0.0.0.0": every interface)
  int port = 502;
  int unit_id = 1;  // 1..247; requests for any other unit get exception 0x0B
  bool writes_enabled = false;
  std::vector<std::string> allowlist;  // writable items: setpoint.N, mode.N, manual.N, mode.box, ack, rearm
  int max_clients = 4;                 // at the limit the longest-idle client makes room
  int max_clients_per_peer = 2;        // connections one IP address may hold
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

class ScadaServer {
 public:
  ScadaServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
              std::shared_ptr<spdlog::logger> log);
  ~ScadaServer();
  ScadaServer(const ScadaServer&) = delete;
  ScadaServer& operator=(const ScadaServer&) = delete;
  // Binds and listens (a clear error if the address cannot be had), then serves on its own thread.
  bool start(std::string* err);
  void stop();

 private:
  struct Client;
  struct Impl;
  void run();
  const Loaded& box_;
  loop::ControlLoop& lp_;
  const SnapshotBus& bus_;
  std::shared_ptr<spdlog::logger> log_;
  std::unique_ptr<Impl> impl_;
  std::atomic<bool> stop_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
