// acequia-rig: the simulated PAC-UPC bench. Runs the canal plant (sim_hal::SimCanal) in real time
// (or k x real time) and exposes its field devices on real protocols -- level sensors on Modbus
// TCP/RTU, gate actuators on CAN (CANopen-style) or Modbus -- so the firmware, a separate process
// with its own field HAL, can be tested hardware-in-the-loop. Faults are injected through a Unix
// control socket. docs/RIG.md is the manual.
//
// Threads: plant (advances SimCanal to catch up with (monotonic - t0) x scale, measures every
// sensor period, device timers of the Modbus gates), Modbus TCP (select over the listener and the
// clients), Modbus RTU (own framing on the serial fd, libmodbus for termios and replies), CAN
// (status/heartbeat timers, NMT, commands, loss of signal) and the control socket. One mutex
// guards the plant and every device's state; this is a test tool, not real-time code.
#include <arpa/inet.h>
#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <modbus.h>
#include <net/if.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/ioctl.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include <fmt/format.h>
#include <CLI/CLI.hpp>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstring>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "acequia/config/site.hpp"
#include "acequia/config/toml_util.hpp"
#include "acequia/hal/can_bus.hpp"
#include "acequia/hal/codec.hpp"
#include "acequia/sim/scenario.hpp"
#include "acequia/sim_hal/sim_canal.hpp"
#include "rig_devices.hpp"

namespace acequia::rig {
namespace {

namespace codec = hal::codec;

volatile std::sig_atomic_t g_signal = 0;
extern "C" void on_signal(int s) {
  g_signal = s;
}

std::int64_t mono_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}
std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}
double sec(std::int64_t ns) {
  return static_cast<double>(ns) * 1e-9;
}

enum class GatesMode : std::uint8_t { kNone, kModbus, kCan };
enum class SensorMode : std::uint8_t { kOk, kStuck, kNan, kRange, kFault };
const char* sensor_mode_name(SensorMode m) {
  switch (m) {
    case SensorMode::kOk:
      return "ok";
    case SensorMode::kStuck:
      return "stuck";
    case SensorMode::kNan:
      return "nan";
    case SensorMode::kRange:
      return "range";
    case SensorMode::kFault:
      return "fault";
  }
  return "?";
}

struct Options {
  std::string site_path, scenario_path, trace_path, control_path;
  double time_scale = 1.0, duration_s = 0.0, sensor_period_s = 1.0, los_timeout_s = 1.0;
  std::string modbus_tcp, modbus_rtu, can_if;
  int baud = 19200;
  std::string parity = "N";
  std::string gates = "none";
  int sensor_unit_base = 10, gate_unit_base = 20, gate_node_base = 0, controller_node = 100;
};

struct Sensor {
  int unit = 0;
  modbus_mapping_t* map = nullptr;
  SensorMode mode = SensorMode::kOk;
  double stuck_m = 0.0, last_m = 0.0;
  std::uint32_t counter = 0;
  std::uint16_t status = 0;
};

struct Gate {
  // the command as the actuator holds it
  double target_m = 0.0;
  bool enable = false, halt = false;
  bool los = false;                                  // loss-of-signal stop (latched until link + new command)
  bool stall = false, local = false, fault = false;  // injected through the control socket
  bool sim_fault = false, sim_local = false;         // reported by SimCanal (scenario events)
  bool moved = false;                                // the position changed in the last fine step
  bool refused = false;                              // the last command was refused (out of range)
  // Modbus
  int unit = 0;
  modbus_mapping_t* map = nullptr;
  std::uint16_t echo = 0;
  std::int64_t last_write_ns = 0;
  bool armed = false;  // LOS supervision starts with the first accepted write
  // CAN
  int node = 0;
  std::uint8_t nmt = codec::kNmtPreOperational;
  std::uint8_t seq = 0;
  bool hb_lost = false;
  bool boot_pending = true;
  codec::Frame last_status{};
  std::int64_t last_status_ns = 0, last_hb_ns = 0, ctrl_hb_ns = 0;
  bool status_sent = false;
};

struct Counters {
  std::uint64_t modbus_requests = 0, modbus_unknown_unit = 0, modbus_silent_drops = 0, modbus_rejected = 0,
                modbus_writes = 0, rtu_frames = 0, rtu_crc_errors = 0, rtu_other_unit = 0, can_malformed = 0,
                can_ignored = 0, can_commands = 0, can_status_tx = 0, can_hb_tx = 0, can_error_frames_rx = 0,
                los_stops = 0, tcp_clients = 0;
};

class Rig {
 public:
  Options o;
  GatesMode gates_mode = GatesMode::kNone;
  control::PlantModel site;  // the plant the devices belong to (limits, ranges)
  sim_hal::SimCanal sim;
  std::mutex mu;
  std::vector<Sensor> sensors;
  std::vector<Gate> gates;
  std::set<int> silent_units;
  Counters c;
  std::int64_t t0_ns = 0;
  std::int64_t steps = 0, steps_per_measure = 10;
  std::FILE* trace = nullptr;
  std::atomic<bool> stop{false}, done{false};
  std::atomic<double> plant_s{0.0};
  // CAN bus-off request from the control socket (seconds; <0 none)
  double bus_off_request_s = -1.0;

  template <typename... A>
  void log(fmt::format_string<A...> f, A&&... a) {
    const std::string m = fmt::format(f, std::forward<A>(a)...);
    fmt::print(stderr, "acequia-rig [wall {:.3f} s, plant {:.1f} s] {}\n", sec(mono_ns() - t0_ns),
               plant_s.load(), m);
  }

  [[nodiscard]] int n_pools() const { return site.n_pools; }
  [[nodiscard]] int n_gates() const { return site.n_gates; }
  [[nodiscard]] const control::Gate& gate_def(int g) const { return site.gates[us(g)]; }

  // ---- gates ----
  [[nodiscard]] bool enable_eff(int g) const {
    const Gate& gt = gates[us(g)];
    if (gates_mode == GatesMode::kCan && gt.nmt != codec::kNmtOperational) return false;
    return gt.enable && !gt.halt && !gt.los && !gt.stall && !gt.fault && !gt.local;
  }
  void apply_gates_locked() {
    hal::OutputFrame out;
    for (int g = 0; g < n_gates(); ++g) {
      out.gates[us(g)].target_m = gates[us(g)].target_m;
      out.gates[us(g)].enable = enable_eff(g);
    }
    (void)sim.write_outputs(out);
  }
  [[nodiscard]] std::uint16_t gate_status_locked(int g) const {
    const Gate& gt = gates[us(g)];
    const control::Gate& d = gate_def(g);
    const double pos = sim.gate_position_m(g);
    std::uint16_t s = 0;
    if (gt.moved) s |= codec::kStMoving;
    if (std::abs(gt.target_m - pos) < 0.5e-6) s |= codec::kStReached;
    if (gt.fault || gt.sim_fault) s |= codec::kStFault;
    if (gt.local || gt.sim_local) s |= codec::kStLocal;
    if (pos >= d.max_opening_m - 1e-6) s |= codec::kStOpenLimit;
    if (pos <= d.min_opening_m + 1e-6) s |= codec::kStClosedLimit;
    return s;
  }
  [[nodiscard]] std::uint8_t gate_error_locked(int g) const {
    const Gate& gt = gates[us(g)];
    if (gt.fault || gt.sim_fault) return kErrFault;
    if (gt.stall) return kErrStall;
    if (gt.los) return kErrLossOfSignal;
    if (gt.local || gt.sim_local) return kErrLocal;
    if (gt.refused) return kErrRefused;
    return kErrNone;
  }
  void refresh_gate_regs_locked() {
    if (gates_mode != GatesMode::kModbus) return;
    for (int g = 0; g < n_gates(); ++g) {
      Gate& gt = gates[us(g)];
      std::uint16_t* ir = gt.map->tab_input_registers;
      codec::put_f32(static_cast<float>(sim.gate_position_m(g)), codec::WordOrder::kHighFirst, ir);
      ir[2] = gate_status_locked(g);
      ir[3] = gt.echo;
    }
  }

  // ---- sensors ----
  void measure_locked() {
    hal::InputFrame in;
    (void)sim.read_inputs(in);
    for (int p = 0; p < n_pools(); ++p) {
      Sensor& s = sensors[us(p)];
      const hal::LevelSample& ls = in.levels[us(p)];
      double v = ls.level_m;
      std::uint16_t st = 0;
      switch (s.mode) {
        case SensorMode::kOk:
          break;
        case SensorMode::kStuck:
          v = s.stuck_m;
          break;
        case SensorMode::kNan:
          v = std::numeric_limits<double>::quiet_NaN();
          break;
        case SensorMode::kRange:
          v = 9.99;
          st |= kSensorOutOfRange;
          break;
        case SensorMode::kFault:
          st |= kSensorFault;
          break;
      }
      const control::Pool& pd = site.pools[us(p)];
      if (std::isfinite(v) && (v < pd.sensor_min_m || v > pd.sensor_max_m)) st |= kSensorOutOfRange;
      s.last_m = v;
      s.counter = ls.counter;
      s.status = st;
      sensor_registers(static_cast<float>(v), st, ls.counter, s.map->tab_input_registers);
    }
    for (int g = 0; g < n_gates(); ++g) {
      gates[us(g)].sim_fault = in.gates[us(g)].fault;
      gates[us(g)].sim_local = in.gates[us(g)].local;
    }
    if (trace != nullptr) {
      std::string row = fmt::format("{:.3f}", sim.time_s());
      for (int p = 0; p < n_pools(); ++p) row += fmt::format(",{:.9f}", sim.true_level_m(p));
      for (int g = 0; g < n_gates(); ++g) row += fmt::format(",{:.9f}", sim.gate_position_m(g));
      std::fprintf(trace, "%s\n", row.c_str());
      std::fflush(trace);
    }
  }

  // ---- Modbus: one request (TCP or RTU ADU; for RTU without checking the CRC again) ----
  void handle_modbus(modbus_t* ctx, const std::uint8_t* req, int len, bool rtu) {
    const int hl = modbus_get_header_length(ctx);
    if (len < hl + 1) return;
    const int unit = req[hl - 1];
    const std::uint8_t* pdu = req + hl;
    const std::size_t pdu_len = static_cast<std::size_t>(len - hl - (rtu ? 2 : 0));
    std::lock_guard<std::mutex> lk(mu);
    ++c.modbus_requests;
    modbus_mapping_t* map = nullptr;
    int gate = -1;
    for (const Sensor& s : sensors)
      if (s.unit == unit) map = s.map;
    if (gates_mode == GatesMode::kModbus)
      for (int g = 0; g < n_gates(); ++g)
        if (gates[us(g)].unit == unit) {
          map = gates[us(g)].map;
          gate = g;
        }
    if (map == nullptr) {
      if (rtu) {  // a serial line has no gateway: somebody else's unit, stay quiet
        ++c.rtu_other_unit;
        return;
      }
      ++c.modbus_unknown_unit;
      modbus_reply_exception(ctx, req, MODBUS_EXCEPTION_GATEWAY_TARGET);
      return;
    }
    if (silent_units.count(unit) != 0) {
      ++c.modbus_silent_drops;
      return;
    }
    if (gate < 0) {
      modbus_reply(ctx, req, len, map);
      return;
    }
    Gate& gt = gates[us(gate)];
    std::uint16_t hr[3];
    const GateWrite w = apply_gate_write(pdu, pdu_len, map->tab_registers, hr);
    if (w == GateWrite::kMalformed) {
      ++c.modbus_rejected;
      modbus_reply_exception(ctx, req, MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE);
      return;
    }
    if (w == GateWrite::kOk) {
      const double t = static_cast<double>(codec::get_f32(hr, codec::WordOrder::kHighFirst));
      const control::Gate& d = gate_def(gate);
      if (!std::isfinite(t) || t < d.min_opening_m - 1e-6 || t > d.max_opening_m + 1e-6) {
        ++c.modbus_rejected;
        gt.refused = true;
        log("gate {} (unit {}): refused target {} m (outside [{}, {}] m or not finite)", gate + 1, unit, t,
            d.min_opening_m, d.max_opening_m);
        modbus_reply_exception(ctx, req, MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE);
        return;
      }
    }
    const int rc = modbus_reply(ctx, req, len, map);
    if (w != GateWrite::kOk || rc < 0) return;
    ++c.modbus_writes;
    gt.last_write_ns = mono_ns();
    gt.armed = true;
    if (gt.local || gt.sim_local) return;  // local/manual: the write is stored, not obeyed
    const std::uint16_t* r = map->tab_registers;
    gt.target_m = static_cast<double>(codec::get_f32(r, codec::WordOrder::kHighFirst));
    gt.enable = (r[2] & codec::kCtlEnable) != 0;
    gt.halt = (r[2] & codec::kCtlHalt) != 0;
    gt.refused = false;
    ++gt.echo;
    if (gt.los) {
      gt.los = false;
      log("gate {} (unit {}): write received, loss-of-signal stop cleared", gate + 1, unit);
    }
    apply_gates_locked();
    refresh_gate_regs_locked();
  }

  // Modbus gates' loss of signal (wall time); called by the plant thread.
  void modbus_los_locked(std::int64_t now) {
    if (gates_mode != GatesMode::kModbus) return;
    const auto timeout = static_cast<std::int64_t>(o.los_timeout_s * 1e9);
    for (int g = 0; g < n_gates(); ++g) {
      Gate& gt = gates[us(g)];
      if (gt.armed && !gt.los && now - gt.last_write_ns > timeout) {
        gt.los = true;
        ++c.los_stops;
        apply_gates_locked();
        log("gate {} (unit {}): no write for {:.2f} s: loss of signal, motor stopped at {:.4f} m", g + 1,
            gt.unit, sec(now - gt.last_write_ns), sim.gate_position_m(g));
      }
    }
  }

  std::string status_line_locked() {
    std::string s = fmt::format("ok t={:.1f} levels=", sim.time_s());
    for (int p = 0; p < n_pools(); ++p) s += fmt::format("{}{:.4f}", p ? "," : "", sim.true_level_m(p));
    s += " sensors=";
    for (int p = 0; p < n_pools(); ++p) {
      const Sensor& x = sensors[us(p)];
      s += fmt::format("{}{}:{}{}", p ? "," : "", x.unit, sensor_mode_name(x.mode),
                       silent_units.count(x.unit) ? "/silent" : "");
    }
    s += " gates=";
    for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}{:.4f}", g ? "," : "", sim.gate_position_m(g));
    s += " targets=";
    for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}{:.4f}", g ? "," : "", gates[us(g)].target_m);
    s += " enabled=";
    for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}{}", g ? "," : "", enable_eff(g) ? 1 : 0);
    s += " los=";
    for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}{}", g ? "," : "", gates[us(g)].los ? 1 : 0);
    s += " status=";
    for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}0x{:02x}", g ? "," : "", gate_status_locked(g));
    if (gates_mode == GatesMode::kCan) {
      s += " nmt=";
      for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}0x{:02x}", g ? "," : "", gates[us(g)].nmt);
    } else if (gates_mode == GatesMode::kModbus) {
      s += " echo=";
      for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}{}", g ? "," : "", gates[us(g)].echo);
    }
    s += fmt::format(
        " modbus_requests={} unknown_unit={} silent_drops={} rejected={} writes={} rtu_frames={} "
        "rtu_crc_errors={} can_commands={} can_malformed={} can_ignored={} can_status_tx={} can_hb_tx={} "
        "los_stops={}",
        c.modbus_requests, c.modbus_unknown_unit, c.modbus_silent_drops, c.modbus_rejected, c.modbus_writes,
        c.rtu_frames, c.rtu_crc_errors, c.can_commands, c.can_malformed, c.can_ignored, c.can_status_tx,
        c.can_hb_tx, c.los_stops);
    return s;
  }

  std::string control_command(const std::string& line);
};

// ---------------------------------------------------------------------------------------------
// plant thread
void plant_thread(Rig& r) {
  const double h = r.sim.step_s();
  while (!r.stop.load()) {
    const std::int64_t now = mono_ns();
    const double target = sec(now - r.t0_ns) * r.o.time_scale;
    {
      std::lock_guard<std::mutex> lk(r.mu);
      // at most 500 fine steps per lock: a plant far behind (high scale, a stopped process) catches
      // up without starving the device threads
      for (int batch = 0; batch < 500 && static_cast<double>(r.steps + 1) * h <= target + 1e-9; ++batch) {
        if (r.o.duration_s > 0.0 && static_cast<double>(r.steps) * h >= r.o.duration_s - 1e-9) {
          r.done.store(true);
          break;
        }
        std::array<double, hal::kMaxGates> before{};
        for (int g = 0; g < r.n_gates(); ++g) before[us(g)] = r.sim.gate_position_m(g);
        r.sim.advance();
        ++r.steps;
        for (int g = 0; g < r.n_gates(); ++g)
          r.gates[us(g)].moved = r.sim.gate_position_m(g) != before[us(g)];
        r.plant_s.store(r.sim.time_s());
        if (r.steps % r.steps_per_measure == 0) r.measure_locked();
      }
      r.modbus_los_locked(now);
      r.refresh_gate_regs_locked();
    }
    if (r.o.duration_s > 0.0 && r.plant_s.load() >= r.o.duration_s - 1e-9) r.done.store(true);
    // sleep until the next fine step is due, at most 2 ms (device timers are checked here too)
    const double next_wall = static_cast<double>(r.steps + 1) * h / r.o.time_scale;
    const double wait_s = std::clamp(next_wall - sec(mono_ns() - r.t0_ns), 0.0, 0.002);
    timespec ts{0, static_cast<long>(wait_s * 1e9)};
    nanosleep(&ts, nullptr);
  }
}

// ---------------------------------------------------------------------------------------------
// Modbus TCP: one listener, several clients (libmodbus tests/bandwidth-server-many-up.c style)
struct TcpServer {
  modbus_t* ctx = nullptr;
  int listen_fd = -1;
  bool open(const std::string& hostport, std::string* err) {
    const auto colon = hostport.rfind(':');
    if (colon == std::string::npos) {
      *err = "--modbus-tcp: expected HOST:PORT, got '" + hostport + "'";
      return false;
    }
    std::string host = hostport.substr(0, colon);
    const std::string port_s = hostport.substr(colon + 1);
    int port = 0;
    try {
      std::size_t pos = 0;
      port = std::stoi(port_s, &pos);
      if (pos != port_s.size() || port < 1 || port > 65535) throw std::out_of_range("port");
    } catch (const std::exception&) {
      *err = "--modbus-tcp: bad port '" + port_s + "'";
      return false;
    }
    if (host.empty() || host == "*") host = "0.0.0.0";
    ctx = modbus_new_tcp(host.c_str(), port);
    if (ctx == nullptr) {
      *err = std::string("modbus_new_tcp: ") + modbus_strerror(errno);
      return false;
    }
    listen_fd = modbus_tcp_listen(ctx, 16);
    if (listen_fd < 0) {
      *err = fmt::format("Modbus TCP listen on {}:{}: {}", host, port, modbus_strerror(errno));
      return false;
    }
    return true;
  }
  ~TcpServer() {
    if (listen_fd >= 0) ::close(listen_fd);
    if (ctx != nullptr) modbus_free(ctx);
  }
};

void tcp_thread(Rig& r, TcpServer& srv) {
  std::set<int> clients;
  std::vector<std::uint8_t> query(MODBUS_TCP_MAX_ADU_LENGTH);
  while (!r.stop.load()) {
    fd_set rd;
    FD_ZERO(&rd);
    FD_SET(srv.listen_fd, &rd);
    int fdmax = srv.listen_fd;
    for (int fd : clients) {
      FD_SET(fd, &rd);
      fdmax = std::max(fdmax, fd);
    }
    timeval tv{0, 100'000};
    const int n = ::select(fdmax + 1, &rd, nullptr, nullptr, &tv);
    if (n <= 0) continue;
    if (FD_ISSET(srv.listen_fd, &rd)) {
      sockaddr_in a{};
      socklen_t al = sizeof a;
      const int fd = ::accept(srv.listen_fd, reinterpret_cast<sockaddr*>(&a), &al);
      if (fd >= 0) {
        if (fd >= FD_SETSIZE) {
          ::close(fd);
        } else {
          clients.insert(fd);
          {
            std::lock_guard<std::mutex> lk(r.mu);
            ++r.c.tcp_clients;
          }
          char ip[INET_ADDRSTRLEN] = "?";
          inet_ntop(AF_INET, &a.sin_addr, ip, sizeof ip);
          r.log("Modbus TCP client connected from {}:{} (fd {}, {} connected)", ip, ntohs(a.sin_port), fd,
                clients.size());
        }
      }
    }
    for (auto it = clients.begin(); it != clients.end();) {
      const int fd = *it;
      if (!FD_ISSET(fd, &rd)) {
        ++it;
        continue;
      }
      modbus_set_socket(srv.ctx, fd);
      const int rc = modbus_receive(srv.ctx, query.data());
      if (rc > 0) {
        r.handle_modbus(srv.ctx, query.data(), rc, false);
        ++it;
      } else if (rc < 0) {
        ::close(fd);
        it = clients.erase(it);
        r.log("Modbus TCP client disconnected (fd {}, {} connected)", fd, clients.size());
      } else {
        ++it;
      }
    }
  }
  for (int fd : clients) ::close(fd);
}

// ---------------------------------------------------------------------------------------------
// Modbus RTU. libmodbus 3.1.6's modbus_receive() drops requests whose unit id is not the
// context's slave (in the RTU backend's integrity check), so one context cannot serve several units
// on one line. The rig frames RTU itself on the fd libmodbus opened and configured: a request ends
// when its function code's length is complete (CRC checked) or, for an unknown function or garbage,
// at an inter-frame silence of 3.5 characters (at least 2 ms). Replies go through modbus_reply on
// the same context: it takes the unit id from the request and appends the CRC.
struct RtuServer {
  modbus_t* ctx = nullptr;
  int fd = -1;
  double t35_s = 0.002;
  bool open(const std::string& dev, int baud, char parity, std::string* err) {
    ctx = modbus_new_rtu(dev.c_str(), baud, parity, 8, 1);
    if (ctx == nullptr) {
      *err = fmt::format("modbus_new_rtu({}): {}", dev, modbus_strerror(errno));
      return false;
    }
    if (modbus_connect(ctx) != 0) {
      *err = fmt::format("Modbus RTU {}: {}", dev, modbus_strerror(errno));
      return false;
    }
    fd = modbus_get_socket(ctx);
    const double char_s = (parity == 'N' ? 10.0 : 11.0) / baud;
    t35_s = std::max(3.5 * char_s, 0.002);
    return true;
  }
  ~RtuServer() {
    if (ctx != nullptr) {
      modbus_close(ctx);
      modbus_free(ctx);
    }
  }
};

void rtu_thread(Rig& r, RtuServer& srv) {
  std::vector<std::uint8_t> buf;
  std::int64_t last_byte_ns = 0;
  std::uint8_t tmp[512];
  auto dispatch = [&](std::size_t n) {
    {
      std::lock_guard<std::mutex> lk(r.mu);
      ++r.c.rtu_frames;
    }
    r.handle_modbus(srv.ctx, buf.data(), static_cast<int>(n), true);
    buf.erase(buf.begin(), buf.begin() + static_cast<std::ptrdiff_t>(n));
  };
  while (!r.stop.load()) {
    pollfd p{srv.fd, POLLIN, 0};
    const int n = ::poll(&p, 1, buf.empty() ? 100 : 1);
    if (n > 0 && (p.revents & POLLIN)) {
      const ssize_t k = ::read(srv.fd, tmp, sizeof tmp);
      if (k > 0) {
        buf.insert(buf.end(), tmp, tmp + k);
        last_byte_ns = mono_ns();
      }
    } else if (n > 0 && (p.revents & (POLLHUP | POLLERR))) {
      timespec ts{0, 50'000'000};  // the other end of a pty went away: wait for it
      nanosleep(&ts, nullptr);
    }
    // complete frames by length
    while (!buf.empty()) {
      const int len = rtu_request_length(buf.data(), buf.size());
      if (len <= 0 || buf.size() < static_cast<std::size_t>(len)) break;
      if (rtu_crc_ok(buf.data(), static_cast<std::size_t>(len))) {
        dispatch(static_cast<std::size_t>(len));
      } else {
        std::lock_guard<std::mutex> lk(r.mu);
        ++r.c.rtu_crc_errors;
        buf.clear();  // resynchronise at the next silence
      }
    }
    // silence ends whatever is left: a frame of unknown length if its CRC holds, else garbage
    if (!buf.empty() && sec(mono_ns() - last_byte_ns) >= srv.t35_s) {
      if (rtu_request_length(buf.data(), buf.size()) < 0 && rtu_crc_ok(buf.data(), buf.size())) {
        dispatch(buf.size());
      } else {
        std::lock_guard<std::mutex> lk(r.mu);
        ++r.c.rtu_crc_errors;
        buf.clear();
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------
// CAN gates
struct CanSide {
  hal::CanBus bus;
  int err_fd = -1;  // a second raw socket: CanBus::send strips CAN_ERR_FLAG, error frames go here
  bool open(const std::string& ifname, const Rig& r, std::string* err) {
    std::vector<std::uint32_t> ids{codec::kCobNmt,
                                   codec::kCobHeartbeat + static_cast<std::uint32_t>(r.o.controller_node)};
    for (const Gate& g : r.gates) ids.push_back(codec::kCobCommand + static_cast<std::uint32_t>(g.node));
    if (!bus.open(ifname, ids, err)) return false;
    err_fd = ::socket(PF_CAN, SOCK_RAW | SOCK_CLOEXEC, CAN_RAW);
    if (err_fd < 0) {
      *err = std::string("socket(PF_CAN) for error frames: ") + std::strerror(errno);
      return false;
    }
    (void)::setsockopt(err_fd, SOL_CAN_RAW, CAN_RAW_FILTER, nullptr, 0);  // receive nothing
    ifreq ifr{};
    std::memcpy(ifr.ifr_name, ifname.c_str(), std::min(ifname.size() + 1, sizeof ifr.ifr_name - 1));
    if (::ioctl(err_fd, SIOCGIFINDEX, &ifr) != 0) {
      *err = ifname + ": " + std::strerror(errno);
      return false;
    }
    sockaddr_can a{};
    a.can_family = AF_CAN;
    a.can_ifindex = ifr.ifr_ifindex;
    if (::bind(err_fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) {
      *err = ifname + ": bind: " + std::strerror(errno);
      return false;
    }
    return true;
  }
  bool send_error(std::uint32_t err_class) const {
    can_frame cf{};
    cf.can_id = CAN_ERR_FLAG | err_class;
    cf.len = CAN_ERR_DLC;
    return ::write(err_fd, &cf, sizeof cf) == static_cast<ssize_t>(sizeof cf);
  }
  ~CanSide() {
    if (err_fd >= 0) ::close(err_fd);
  }
};

void can_handle_frame_locked(Rig& r, const codec::Frame& f, std::int64_t now) {
  const auto ctrl_hb = codec::kCobHeartbeat + static_cast<std::uint32_t>(r.o.controller_node);
  if (f.id == ctrl_hb) {
    if (f.dlc != 1) {
      ++r.c.can_malformed;
      return;
    }
    for (Gate& g : r.gates) g.ctrl_hb_ns = now;
    return;
  }
  if (f.id == codec::kCobNmt) {
    NmtCommand n;
    if (decode_nmt(f, &n) != codec::DecodeError::kOk) {
      ++r.c.can_malformed;
      return;
    }
    for (int gi = 0; gi < r.n_gates(); ++gi) {
      Gate& g = r.gates[us(gi)];
      if (n.node != 0 && n.node != g.node) continue;
      const std::uint8_t before = g.nmt;
      switch (n.cs) {
        case kNmtStart:
          g.nmt = codec::kNmtOperational;
          if (before != codec::kNmtOperational) g.ctrl_hb_ns = now;  // the LOS timer starts now
          break;
        case kNmtStop:
          g.nmt = kNmtStopped;
          break;
        case kNmtEnterPreOp:
          g.nmt = codec::kNmtPreOperational;
          break;
        default:  // reset node / communication: back to boot-up, command forgotten
          g.nmt = codec::kNmtPreOperational;
          g.enable = g.halt = g.los = g.refused = false;
          g.seq = 0;
          g.boot_pending = true;
          break;
      }
      if (before != g.nmt || n.cs == kNmtResetNode || n.cs == kNmtResetComm)
        r.log("gate {} (node {}): NMT 0x{:02x}: state 0x{:02x} -> 0x{:02x}", gi + 1, g.node, n.cs, before,
              g.nmt);
    }
    r.apply_gates_locked();
    return;
  }
  for (int gi = 0; gi < r.n_gates(); ++gi) {
    Gate& g = r.gates[us(gi)];
    if (f.id != codec::kCobCommand + static_cast<std::uint32_t>(g.node)) continue;
    const control::Gate& d = r.gate_def(gi);
    CanCommand cmd;
    const codec::DecodeError e = decode_command(g.node, f, d.min_opening_m, d.max_opening_m, &cmd);
    if (e != codec::DecodeError::kOk) {
      ++r.c.can_malformed;
      if (e == codec::DecodeError::kOutOfRange) g.refused = true;
      if (r.c.can_malformed <= 20 || r.c.can_malformed % 100 == 0)
        r.log("gate {} (node {}): malformed command ignored (dlc {}, {}; {} so far)", gi + 1, g.node, f.dlc,
              e == codec::DecodeError::kOutOfRange ? "target out of range" : "wrong length",
              r.c.can_malformed);
      return;
    }
    if (g.nmt != codec::kNmtOperational || g.local || g.sim_local) {
      ++r.c.can_ignored;
      return;
    }
    if (g.los) {
      if (sec(now - g.ctrl_hb_ns) > r.o.los_timeout_s) {  // the controller is still silent
        ++r.c.can_ignored;
        return;
      }
      g.los = false;
      r.log("gate {} (node {}): heartbeat back and new command: loss-of-signal stop cleared", gi + 1, g.node);
    }
    ++r.c.can_commands;
    g.target_m = cmd.target_m;
    g.enable = (cmd.control & codec::kCtlEnable) != 0;
    g.halt = (cmd.control & codec::kCtlHalt) != 0;
    g.seq = cmd.seq;
    g.refused = false;
    r.apply_gates_locked();
    return;
  }
}

void can_thread(Rig& r, CanSide& can) {
  const std::int64_t status_period = 100'000'000, status_min_gap = 10'000'000, hb_period = 200'000'000;
  std::int64_t bus_off_until = 0;
  bool bus_off = false;
  while (!r.stop.load()) {
    const std::int64_t now = mono_ns();
    codec::Frame f;
    codec::BusErrors be;
    {
      std::lock_guard<std::mutex> lk(r.mu);
      for (int k = 0; k < 256; ++k) {
        const int rc = can.bus.receive(&f, &be);
        if (rc == 0) break;
        if (rc == 2) {
          ++r.c.can_error_frames_rx;
          continue;
        }
        if (!bus_off) can_handle_frame_locked(r, f, now);  // a bus-off node hears nothing either
      }
      if (r.bus_off_request_s >= 0.0) {
        bus_off = true;
        bus_off_until = now + static_cast<std::int64_t>(r.bus_off_request_s * 1e9);
        r.log("CAN: bus-off error frame sent ({}), silent for {:.2f} s",
              can.send_error(CAN_ERR_BUSOFF) ? "ok" : std::strerror(errno), r.bus_off_request_s);
        r.bus_off_request_s = -1.0;
      }
      if (bus_off && now >= bus_off_until) {
        bus_off = false;
        r.log("CAN: bus-off over, restarted error frame sent ({})",
              can.send_error(CAN_ERR_RESTARTED) ? "ok" : std::strerror(errno));
      }
      // loss of signal
      for (int gi = 0; gi < r.n_gates(); ++gi) {
        Gate& g = r.gates[us(gi)];
        if (g.nmt == codec::kNmtOperational && !g.los && sec(now - g.ctrl_hb_ns) > r.o.los_timeout_s) {
          g.los = true;
          ++r.c.los_stops;
          r.apply_gates_locked();
          r.log(
              "gate {} (node {}): no controller heartbeat (0x{:03x}) for {:.2f} s: loss of signal, motor "
              "stopped at {:.4f} m",
              gi + 1, g.node, codec::kCobHeartbeat + static_cast<std::uint32_t>(r.o.controller_node),
              sec(now - g.ctrl_hb_ns), r.sim.gate_position_m(gi));
        }
      }
      if (!bus_off) {
        for (int gi = 0; gi < r.n_gates(); ++gi) {
          Gate& g = r.gates[us(gi)];
          if (g.boot_pending) {  // CANopen boot-up message
            g.boot_pending = false;
            if (can.bus.send(codec::encode_heartbeat(g.node, 0x00))) ++r.c.can_hb_tx;
            g.last_hb_ns = now;
          }
          const codec::Frame s = encode_status(g.node, r.sim.gate_position_m(gi), r.gate_status_locked(gi),
                                               g.seq, r.gate_error_locked(gi));
          const bool changed = !g.status_sent || s.data != g.last_status.data;
          if ((changed && now - g.last_status_ns >= status_min_gap) ||
              now - g.last_status_ns >= status_period) {
            if (can.bus.send(s)) ++r.c.can_status_tx;
            g.last_status = s;
            g.last_status_ns = now;
            g.status_sent = true;
          }
          if (!g.hb_lost && now - g.last_hb_ns >= hb_period) {
            if (can.bus.send(codec::encode_heartbeat(g.node, g.nmt))) ++r.c.can_hb_tx;
            g.last_hb_ns = now;
          }
        }
      }
    }
    timespec ts{0, 2'000'000};  // CanBus has no fd to poll on: 2 ms ticks
    nanosleep(&ts, nullptr);
  }
}

// ---------------------------------------------------------------------------------------------
// control socket: one line in, one line out
bool parse_index(const std::string& s, int n, int* i) {
  try {
    std::size_t pos = 0;
    const int v = std::stoi(s, &pos);
    if (pos != s.size() || v < 1 || v > n) return false;
    *i = v - 1;
    return true;
  } catch (const std::exception&) {
    return false;
  }
}

std::string Rig::control_command(const std::string& line) {
  const std::vector<std::string> w = split_words(line);
  if (w.empty()) return "error empty command";
  std::lock_guard<std::mutex> lk(mu);
  const std::string& cmd = w[0];
  if (cmd == "time" && w.size() == 1)
    return fmt::format("ok plant_s={:.3f} wall_s={:.3f} scale={}", sim.time_s(), sec(mono_ns() - t0_ns),
                       o.time_scale);
  if (cmd == "status" && w.size() == 1) return status_line_locked();
  if (cmd == "help")
    return "ok commands: sensor I stuck|nan|range|silent|fault|ok; gate I stall|local|remote|fault|ok; "
           "heartbeat I lost|ok; device UNIT silent|ok; bus-off SECONDS; status; time";
  if (cmd == "sensor" && w.size() == 3) {
    int p = 0;
    if (!parse_index(w[1], n_pools(), &p))
      return fmt::format("error sensor index '{}' not in 1..{}", w[1], n_pools());
    Sensor& s = sensors[us(p)];
    const std::string& a = w[2];
    if (a == "silent") {
      silent_units.insert(s.unit);
    } else if (a == "stuck") {
      s.mode = SensorMode::kStuck;
      s.stuck_m = s.last_m;
    } else if (a == "nan") {
      s.mode = SensorMode::kNan;
    } else if (a == "range") {
      s.mode = SensorMode::kRange;
    } else if (a == "fault") {
      s.mode = SensorMode::kFault;
    } else if (a == "ok") {
      s.mode = SensorMode::kOk;
      silent_units.erase(s.unit);
    } else {
      return fmt::format("error sensor action '{}' not one of stuck, nan, range, silent, fault, ok", a);
    }
    log("fault injection: sensor {} (unit {}) {}", p + 1, s.unit, a);
    return fmt::format("ok sensor {} unit {} {}", p + 1, s.unit, a);
  }
  if (cmd == "gate" && w.size() == 3) {
    int g = 0;
    if (!parse_index(w[1], n_gates(), &g))
      return fmt::format("error gate index '{}' not in 1..{}", w[1], n_gates());
    Gate& gt = gates[us(g)];
    const std::string& a = w[2];
    if (a == "stall") {
      gt.stall = true;
    } else if (a == "local") {
      gt.local = true;
    } else if (a == "remote") {
      gt.local = false;
    } else if (a == "fault") {
      gt.fault = true;
    } else if (a == "ok") {
      gt.stall = gt.fault = false;
    } else {
      return fmt::format("error gate action '{}' not one of stall, local, remote, fault, ok", a);
    }
    apply_gates_locked();
    refresh_gate_regs_locked();
    log("fault injection: gate {} {}", g + 1, a);
    return fmt::format("ok gate {} {}", g + 1, a);
  }
  if (cmd == "heartbeat" && w.size() == 3) {
    int g = 0;
    if (!parse_index(w[1], n_gates(), &g))
      return fmt::format("error gate index '{}' not in 1..{}", w[1], n_gates());
    if (w[2] != "lost" && w[2] != "ok") return "error heartbeat action must be lost or ok";
    if (gates_mode != GatesMode::kCan) return "error heartbeat: the gates are not on CAN (--gates can)";
    gates[us(g)].hb_lost = w[2] == "lost";
    log("fault injection: gate {} heartbeat {}", g + 1, w[2]);
    return fmt::format("ok heartbeat {} {}", g + 1, w[2]);
  }
  if (cmd == "device" && w.size() == 3) {
    int unit = 0;
    if (!parse_index(w[1], 247, &unit)) return fmt::format("error unit id '{}' not in 1..247", w[1]);
    ++unit;
    if (w[2] == "silent") {
      silent_units.insert(unit);
    } else if (w[2] == "ok") {
      silent_units.erase(unit);
    } else {
      return "error device action must be silent or ok";
    }
    log("fault injection: Modbus unit {} {}", unit, w[2]);
    return fmt::format("ok device {} {}", unit, w[2]);
  }
  if (cmd == "bus-off" && w.size() == 2) {
    if (gates_mode != GatesMode::kCan) return "error bus-off: the gates are not on CAN (--gates can)";
    double s = 0.0;
    try {
      std::size_t pos = 0;
      s = std::stod(w[1], &pos);
      if (pos != w[1].size() || !(s >= 0.0) || s > 3600.0) throw std::out_of_range("s");
    } catch (const std::exception&) {
      return fmt::format("error bus-off: '{}' is not a number of seconds in [0, 3600]", w[1]);
    }
    bus_off_request_s = s;
    log("fault injection: CAN bus-off for {:.2f} s", s);
    return fmt::format("ok bus-off {}", s);
  }
  return fmt::format("error unknown command '{}' (try help)", line);
}

struct ControlServer {
  int fd = -1;
  std::string path;
  bool open(const std::string& p, std::string* err) {
    path = p;
    sockaddr_un a{};
    if (p.size() >= sizeof a.sun_path) {
      *err = "--control: path too long: " + p;
      return false;
    }
    fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (fd < 0) {
      *err = std::string("control socket: ") + std::strerror(errno);
      return false;
    }
    a.sun_family = AF_UNIX;
    std::memcpy(a.sun_path, p.c_str(), p.size() + 1);
    ::unlink(p.c_str());
    if (::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(fd, 8) != 0) {
      *err = fmt::format("control socket {}: {}", p, std::strerror(errno));
      return false;
    }
    return true;
  }
  ~ControlServer() {
    if (fd >= 0) {
      ::close(fd);
      ::unlink(path.c_str());
    }
  }
};

void control_thread(Rig& r, ControlServer& srv) {
  std::map<int, std::string> clients;  // fd -> partial line
  while (!r.stop.load()) {
    std::vector<pollfd> fds{{srv.fd, POLLIN, 0}};
    for (const auto& [fd, b] : clients) fds.push_back({fd, POLLIN, 0});
    if (::poll(fds.data(), fds.size(), 100) <= 0) continue;
    if (fds[0].revents & POLLIN) {
      const int c = ::accept4(srv.fd, nullptr, nullptr, SOCK_CLOEXEC);
      if (c >= 0) clients[c] = "";
    }
    for (std::size_t i = 1; i < fds.size(); ++i) {
      if (fds[i].revents == 0) continue;
      const int fd = fds[i].fd;
      char b[512];
      const ssize_t n = ::read(fd, b, sizeof b);
      if (n <= 0) {
        ::close(fd);
        clients.erase(fd);
        continue;
      }
      std::string& acc = clients[fd];
      acc.append(b, static_cast<std::size_t>(n));
      bool close_it = false;
      for (auto nl = acc.find('\n'); nl != std::string::npos; nl = acc.find('\n')) {
        std::string line = acc.substr(0, nl);
        acc.erase(0, nl + 1);
        if (!line.empty() && line.back() == '\r') line.pop_back();
        const std::string reply = r.control_command(line) + "\n";
        if (::send(fd, reply.data(), reply.size(), MSG_NOSIGNAL) < 0) close_it = true;
      }
      if (acc.size() > 4096) close_it = true;
      if (close_it) {
        ::close(fd);
        clients.erase(fd);
      }
    }
  }
  for (const auto& [fd, b] : clients) ::close(fd);
}

}  // namespace
}  // namespace acequia::rig

int main(int argc, char** argv) {
  using namespace acequia;
  using namespace acequia::rig;
  CLI::App app{
      "acequia-rig: the simulated PAC-UPC bench for hardware-in-the-loop tests. Runs the canal plant\n"
      "(the firmware's SimCanal) in real time, or --time-scale K times faster, and exposes its field\n"
      "devices on real protocols; the firmware runs as a separate process with its own field HAL.\n\n"
      "Device map (i = 1..n, 1-based; ids are options):\n"
      "  level sensor i   Modbus unit 10+i: IR 0-1 level [m] float32 high word first, IR 2 status\n"
      "                   (bit 0 fault, bit 1 out of range), IR 3 measurement counter (u16); one\n"
      "                   measurement per --sensor-period plant seconds\n"
      "  gate i on CAN    node i: command 0x200+i, status 0x180+i (on change, at least every 100 ms),\n"
      "  (--gates can)    heartbeat 0x700+i every 200 ms; pre-operational until NMT start (0x000\n"
      "                   {01 i} or {01 00}); stops where it stands when the controller's heartbeat\n"
      "                   0x700+--controller-node is missing for --los-timeout s\n"
      "  gate i on Modbus unit 20+i: HR 0-1 target [m] float32 high word first, HR 2 control word\n"
      "  (--gates modbus) (bit 0 enable, bit 1 halt, bit 7 fault reset); IR 0-1 opening, IR 2 status,\n"
      "                   IR 3 accepted-write counter; stops when no write arrives for --los-timeout s\n"
      "One Modbus TCP endpoint serves every unit (unknown unit: exception 0x0B); the RTU line serves\n"
      "the same units. Fault injection: --control socket, one line per command (`help`).\n"
      "Trace: CSV per sensor period: t_s, true levels, gate openings.\n\n"
      "Example:\n"
      "  acequia-rig --site deploy/sites/pac-upc/site.toml --modbus-tcp 127.0.0.1:1502 --gates can \\\n"
      "      --can-if vcan0 --control /run/acequia-rig.sock --time-scale 10\n\n"
      "Exit status: 0 done (--duration reached, SIGTERM or SIGINT), 2 bad option or input file,\n"
      "3 a transport could not be opened."};
  Options o;
  app.add_option("--site", o.site_path, "site file (TOML); default: the scenario's site");
  app.add_option("--scenario", o.scenario_path,
                 "scenario file: plant perturbation, noise, plant events (in plant time)");
  app.add_option("--time-scale", o.time_scale, "plant seconds per wall second")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 1000.0));
  app.add_option("--duration", o.duration_s, "plant seconds to run, then exit 0 (0: until SIGTERM/SIGINT)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--sensor-period", o.sensor_period_s,
                 "plant seconds between sensor measurements (a multiple of the plant step)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--modbus-tcp", o.modbus_tcp, "Modbus TCP slave on HOST:PORT (e.g. 127.0.0.1:1502)");
  app.add_option("--modbus-rtu", o.modbus_rtu,
                 "Modbus RTU slave on this serial device (8 data bits, 1 stop)");
  app.add_option("--baud", o.baud, "RTU baud rate")->capture_default_str()->check(CLI::Range(1200, 921600));
  app.add_option("--parity", o.parity, "RTU parity: N, E or O")
      ->capture_default_str()
      ->check(CLI::IsMember({"N", "E", "O"}));
  app.add_option("--gates", o.gates, "gate actuators: none, can or modbus")
      ->capture_default_str()
      ->check(CLI::IsMember({"none", "can", "modbus"}));
  app.add_option("--can-if", o.can_if, "SocketCAN interface for --gates can (e.g. vcan0)");
  app.add_option("--controller-node", o.controller_node, "the controller's CANopen node id (its heartbeat)")
      ->capture_default_str()
      ->check(CLI::Range(1, 127));
  app.add_option("--los-timeout", o.los_timeout_s, "loss-of-signal timeout [s wall]")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--sensor-unit-base", o.sensor_unit_base, "sensor i is Modbus unit BASE+i")
      ->capture_default_str()
      ->check(CLI::Range(0, 239));
  app.add_option("--gate-unit-base", o.gate_unit_base, "Modbus gate i is unit BASE+i")
      ->capture_default_str()
      ->check(CLI::Range(0, 239));
  app.add_option("--gate-node-base", o.gate_node_base, "CAN gate i is node BASE+i")
      ->capture_default_str()
      ->check(CLI::Range(0, 119));
  app.add_option("--trace", o.trace_path, "CSV trace file (written every sensor period)");
  app.add_option("--control", o.control_path, "fault-injection control socket (Unix stream socket path)");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;
  }

  Rig rig;
  rig.o = o;
  rig.gates_mode = o.gates == "can"      ? GatesMode::kCan
                   : o.gates == "modbus" ? GatesMode::kModbus
                                         : GatesMode::kNone;
  auto bad = [](const std::string& m) {
    fmt::print(stderr, "acequia-rig: {}\n", m);
    return 2;
  };
  if (rig.gates_mode == GatesMode::kCan && o.can_if.empty()) return bad("--gates can needs --can-if");
  if (rig.gates_mode != GatesMode::kCan && !o.can_if.empty()) return bad("--can-if needs --gates can");
  if (o.modbus_tcp.empty() && o.modbus_rtu.empty() && rig.gates_mode != GatesMode::kCan)
    return bad("nothing to serve: give --modbus-tcp and/or --modbus-rtu (and --gates)");
  std::vector<sim_hal::PlantEvent> events;
  sim_hal::SimSettings ss;
  control::PlantModel plant;
  try {
    std::optional<sim::Scenario> sc;
    if (!o.scenario_path.empty()) sc = sim::load_scenario(o.scenario_path);
    std::string site_path = o.site_path;
    if (site_path.empty() && sc) site_path = sc->site_path;
    if (site_path.empty()) return bad("--site is required (or a scenario that names its site)");
    rig.site = config::load_site(site_path);
    plant = rig.site;
    if (sc) {
      sim::check_scenario(*sc, rig.site);
      plant = control::perturbed(rig.site, sc->gain_scale, sc->delay_scale);
      ss = sc->sim;
      events = sc->plant_events;
    }
  } catch (const std::exception& e) {
    return bad(e.what());
  }
  std::string err;
  if (!rig.sim.configure(plant, ss, events, &err)) return bad("simulated canal: " + err);
  {
    const double m = o.sensor_period_s / rig.sim.step_s();
    if (std::abs(m - std::round(m)) > 1e-6 || std::round(m) < 1.0)
      return bad(fmt::format("--sensor-period {} s is not a multiple of the plant step {} s",
                             o.sensor_period_s, rig.sim.step_s()));
    rig.steps_per_measure = static_cast<std::int64_t>(std::llround(m));
  }
  const int np = rig.n_pools(), ng = rig.n_gates();
  if (o.sensor_unit_base + np > 247 || o.gate_unit_base + ng > 247) return bad("unit ids above 247");
  if (rig.gates_mode == GatesMode::kModbus &&
      !(o.gate_unit_base + ng <= o.sensor_unit_base || o.sensor_unit_base + np <= o.gate_unit_base))
    return bad("sensor and gate unit ids overlap");
  if (rig.gates_mode == GatesMode::kCan && o.controller_node > o.gate_node_base &&
      o.controller_node <= o.gate_node_base + ng)
    return bad(fmt::format("--controller-node {} is a gate's node id", o.controller_node));

  for (int p = 0; p < np; ++p) {
    Sensor s;
    s.unit = o.sensor_unit_base + p + 1;
    s.map = modbus_mapping_new(0, 0, 0, 4);
    rig.sensors.push_back(s);
  }
  for (int g = 0; g < ng; ++g) {
    Gate gt;
    gt.target_m = rig.sim.gate_position_m(g);
    gt.unit = o.gate_unit_base + g + 1;
    gt.node = o.gate_node_base + g + 1;
    if (rig.gates_mode == GatesMode::kModbus) {
      gt.map = modbus_mapping_new(0, 0, 3, 4);
      codec::put_f32(static_cast<float>(gt.target_m), codec::WordOrder::kHighFirst, gt.map->tab_registers);
    }
    rig.gates.push_back(gt);
  }
  rig.t0_ns = mono_ns();

  if (!o.trace_path.empty()) {
    rig.trace = std::fopen(o.trace_path.c_str(), "w");
    if (rig.trace == nullptr) return bad(fmt::format("--trace {}: {}", o.trace_path, std::strerror(errno)));
    std::string h = "t_s";
    for (int p = 0; p < np; ++p) h += fmt::format(",level_{}_m", p + 1);
    for (int g = 0; g < ng; ++g) h += fmt::format(",gate_{}_m", g + 1);
    std::fprintf(rig.trace, "%s\n", h.c_str());
  }
  // transports (exit 3 when one cannot be opened)
  std::unique_ptr<TcpServer> tcp;
  std::unique_ptr<RtuServer> rtu;
  std::unique_ptr<CanSide> can;
  std::unique_ptr<ControlServer> ctl;
  auto fail = [&](const std::string& m) {
    fmt::print(stderr, "acequia-rig: {}\n", m);
    return 3;
  };
  if (!o.modbus_tcp.empty()) {
    tcp = std::make_unique<TcpServer>();
    if (!tcp->open(o.modbus_tcp, &err)) return err.rfind("--", 0) == 0 ? bad(err) : fail(err);
  }
  if (!o.modbus_rtu.empty()) {
    rtu = std::make_unique<RtuServer>();
    if (!rtu->open(o.modbus_rtu, o.baud, o.parity[0], &err)) return fail(err);
  }
  if (rig.gates_mode == GatesMode::kCan) {
    can = std::make_unique<CanSide>();
    if (!can->open(o.can_if, rig, &err)) return fail(err);
  }
  if (!o.control_path.empty()) {
    ctl = std::make_unique<ControlServer>();
    if (!ctl->open(o.control_path, &err)) return fail(err);
  }

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGTERM, &sa, nullptr);
  sigaction(SIGINT, &sa, nullptr);
  std::signal(SIGPIPE, SIG_IGN);

  {
    std::lock_guard<std::mutex> lk(rig.mu);
    rig.apply_gates_locked();
    rig.measure_locked();  // t = 0: the registers hold a first measurement
    rig.refresh_gate_regs_locked();
  }
  std::string map = fmt::format("sensors on units {}..{}", o.sensor_unit_base + 1, o.sensor_unit_base + np);
  if (rig.gates_mode == GatesMode::kModbus)
    map += fmt::format(", gates on Modbus units {}..{}", o.gate_unit_base + 1, o.gate_unit_base + ng);
  if (rig.gates_mode == GatesMode::kCan)
    map += fmt::format(", gates on CAN {} nodes {}..{} (controller node {})", o.can_if, o.gate_node_base + 1,
                       o.gate_node_base + ng, o.controller_node);
  rig.t0_ns = mono_ns();
  rig.log("site '{}' ({} pools, {} gates){}, time scale {}, sensor period {} s, LOS {} s; {}{}{}{}",
          rig.site.site_name, np, ng, o.scenario_path.empty() ? "" : ", scenario " + o.scenario_path,
          o.time_scale, o.sensor_period_s, o.los_timeout_s, map,
          o.modbus_tcp.empty() ? "" : "; Modbus TCP " + o.modbus_tcp,
          o.modbus_rtu.empty() ? "" : fmt::format("; Modbus RTU {} {} 8{}1", o.modbus_rtu, o.baud, o.parity),
          o.control_path.empty() ? "" : "; control " + o.control_path);

  std::vector<std::thread> th;
  th.emplace_back(plant_thread, std::ref(rig));
  if (tcp) th.emplace_back(tcp_thread, std::ref(rig), std::ref(*tcp));
  if (rtu) th.emplace_back(rtu_thread, std::ref(rig), std::ref(*rtu));
  if (can) th.emplace_back(can_thread, std::ref(rig), std::ref(*can));
  if (ctl) th.emplace_back(control_thread, std::ref(rig), std::ref(*ctl));
  while (g_signal == 0 && !rig.done.load()) {
    timespec ts{0, 20'000'000};
    nanosleep(&ts, nullptr);
  }
  rig.stop.store(true);
  for (auto& t : th) t.join();
  if (g_signal != 0)
    rig.log("signal {}: stopping", static_cast<int>(g_signal));
  else
    rig.log("--duration {} s reached: stopping", o.duration_s);
  if (rig.trace != nullptr) std::fclose(rig.trace);
  for (Sensor& s : rig.sensors) modbus_mapping_free(s.map);
  for (Gate& g : rig.gates)
    if (g.map != nullptr) modbus_mapping_free(g.map);
  return 0;
}
