// The rig's devices and plant: what a sensor or an actuator does with a request, the plant thread,
// the status line and the fault-injection commands (docs/RIG.md).
#include "rig.hpp"

#include <time.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "acequia/formats/strict_number.hpp"
#include "acequia/hal/modbus_server.hpp"

namespace acequia::rig {
namespace {
bool parse_index(const std::string& s, int n, int* i) {
  long v = 0;
  if (!formats::parse_int(s, 1, n, &v)) return false;
  *i = static_cast<int>(v - 1);
  return true;
}
}  // namespace

bool Rig::enable_eff(int g) const {
  const Gate& gt = gates[us(g)];
  if (gates_mode == GatesMode::kCan && gt.nmt != codec::kNmtOperational) return false;
  return gt.enable && !gt.halt && !gt.los && !gt.stall && !gt.fault && !gt.local;
}

void Rig::apply_gates_locked() {
  hal::OutputFrame out;
  for (int g = 0; g < n_gates(); ++g) {
    out.gates[us(g)].target_m = gates[us(g)].target_m;
    out.gates[us(g)].enable = enable_eff(g);
    out.gates[us(g)].fault_reset = gates[us(g)].reset;
  }
  (void)sim->write_outputs(out);
}

std::uint16_t Rig::gate_status_locked(int g) const {
  const Gate& gt = gates[us(g)];
  const control::Gate& d = gate_def(g);
  const double pos = sim->gate_position_m(g);
  std::uint16_t s = 0;
  if (gt.moved) s |= codec::kStMoving;
  if (std::abs(gt.target_m - pos) < 0.5e-6) s |= codec::kStReached;
  if (gt.fault || gt.sim_fault) s |= codec::kStFault;
  if (gt.local || gt.sim_local) s |= codec::kStLocal;
  if (pos >= d.max_opening_m - 1e-6) s |= codec::kStOpenLimit;
  if (pos <= d.min_opening_m + 1e-6) s |= codec::kStClosedLimit;
  return s;
}

std::uint8_t Rig::gate_error_locked(int g) const {
  const Gate& gt = gates[us(g)];
  if (gt.fault || gt.sim_fault) return kErrFault;
  if (gt.stall) return kErrStall;
  if (gt.los) return kErrLossOfSignal;
  if (gt.local || gt.sim_local) return kErrLocal;
  if (gt.refused) return kErrRefused;
  return kErrNone;
}

void Rig::refresh_gate_regs_locked() {
  if (gates_mode != GatesMode::kModbus) return;
  const hal::GateProfile& gp = gate_profile;
  for (int g = 0; g < n_gates(); ++g) {
    Gate& gt = gates[us(g)];
    auto tab = [&](const hal::RegField& f) {
      return f.table == hal::RegTable::kInput ? gt.ir.data() : gt.hr.data();
    };
    const hal::RegSpan whole{0, 65536};
    (void)hal::encode_field(gp.position, sim->gate_position_m(g), tab(gp.position), whole,
                            codec::WordOrder::kHighFirst);
    tab(gp.status)[gp.status.address] = hal::device_gate_status(gp, gate_status_locked(g));
    if (gp.echo.present) tab(gp.echo)[gp.echo.address] = gt.echo;
  }
}

void Rig::measure_locked() {
  hal::InputFrame in;
  (void)sim->read_inputs(in);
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
    const hal::SensorProfile& sp = sensor_profile;
    auto tab = [&](const hal::RegField& f) {
      return f.table == hal::RegTable::kInput ? s.ir.data() : s.hr.data();
    };
    const hal::RegSpan whole{0, 65536};
    if (!std::isfinite(v) && sp.level.type == hal::RegType::kFloat32) {
      // A float register can carry the NaN a broken transmitter sends.
      codec::put_f32(static_cast<float>(v),
                     sp.level.order == hal::FieldOrder::kLowFirst ? codec::WordOrder::kLowFirst
                                                                  : codec::WordOrder::kHighFirst,
                     tab(sp.level) + sp.level.address);
    } else if (!hal::encode_field(sp.level, v, tab(sp.level), whole, codec::WordOrder::kHighFirst)) {
      // Not representable in the profile's integer type (NaN, far out of range): what such a
      // transmitter does -- it saturates and flags the reading.
      (void)hal::encode_field(sp.level, std::isnan(v) ? pd.sensor_min_m : std::clamp(v, -1e3, 1e3),
                              tab(sp.level), whole, codec::WordOrder::kHighFirst);
      st |= kSensorFault;
    }
    if (sp.status.present)
      tab(sp.status)[sp.status.address] = hal::device_sensor_status(
          sp, static_cast<std::uint16_t>(((st & kSensorFault) != 0 ? hal::kSensorFault : 0) |
                                         ((st & kSensorOutOfRange) != 0 ? hal::kSensorRange : 0)));
    if (sp.counter.present)
      tab(sp.counter)[sp.counter.address] = static_cast<std::uint16_t>(ls.counter & 0xFFFFU);
  }
  for (int g = 0; g < n_gates(); ++g) {
    gates[us(g)].sim_fault = in.gates[us(g)].fault;
    gates[us(g)].sim_local = in.gates[us(g)].local;
  }
  if (trace != nullptr) {
    std::string row = fmt::format("{:.3f}", sim->time_s());
    for (int p = 0; p < n_pools(); ++p) row += fmt::format(",{:.9f}", sim->true_level_m(p));
    for (int g = 0; g < n_gates(); ++g) row += fmt::format(",{:.9f}", sim->gate_position_m(g));
    std::fprintf(trace, "%s\n", row.c_str());
    std::fflush(trace);
  }
}

std::size_t Rig::handle_modbus_pdu(int unit, const std::uint8_t* pdu, std::size_t n, std::uint8_t* out,
                                   bool rtu) {
  std::lock_guard<std::mutex> lk(mu);
  ++c.modbus_requests;
  Sensor* sensor = nullptr;
  int gate = -1;
  for (Sensor& s : sensors)
    if (s.unit == unit) sensor = &s;
  if (gates_mode == GatesMode::kModbus)
    for (int g = 0; g < n_gates(); ++g)
      if (gates[us(g)].unit == unit) gate = g;
  if (sensor == nullptr && gate < 0) {
    if (rtu) {  // a serial line has no gateway: somebody else's unit, stay quiet
      ++c.rtu_other_unit;
      return 0;
    }
    ++c.modbus_unknown_unit;
    return hal::mb::exception_pdu(n > 0 ? pdu[0] : 0, hal::mb::kExGatewayTarget, out);
  }
  if (silent_units.count(unit) != 0) {
    ++c.modbus_silent_drops;
    return 0;
  }
  // An actuator whose position cannot be read (its encoder failed): reads get exception 0x04,
  // writes are still taken.
  if (gate >= 0 && gates[us(gate)].unreadable && n > 0 &&
      (pdu[0] == hal::mb::kFcReadHolding || pdu[0] == hal::mb::kFcReadInput))
    return hal::mb::exception_pdu(pdu[0], hal::mb::kExServerFailure, out);
  if (gate < 0) {
    // A sensor's registers are its readings: written by nobody but itself.
    auto read_only = [](int, const std::uint16_t*, int) -> std::uint8_t {
      return hal::mb::kExIllegalAddress;
    };
    return hal::mb::respond(hal::mb::RegisterTable{sensor->ir.data(), static_cast<int>(sensor->ir.size()),
                                                   sensor->hr.data(), static_cast<int>(sensor->hr.size())},
                            pdu, n, out, read_only);
  }
  Gate& gt = gates[us(gate)];
  const control::Gate& d = gate_def(gate);
  bool wrote = false, counted = false;
  // A write is checked on a copy of the holding registers before it is stored: a target outside
  // the travel (or not finite) is refused and the gate keeps its last command.
  const hal::GateProfile& gp = gate_profile;
  const hal::RegSpan whole{0, 65536};
  auto check = [&](int addr, const std::uint16_t* v, int cnt) -> std::uint8_t {
    std::vector<std::uint16_t> hr = gt.hr;
    for (int i = 0; i < cnt; ++i) hr[us(addr + i)] = v[i];
    const double t = hal::decode_field(gp.target, hr.data(), whole, codec::WordOrder::kHighFirst);
    if (!std::isfinite(t) || t < d.min_opening_m - 1e-6 || t > d.max_opening_m + 1e-6) {
      ++c.modbus_rejected;
      counted = true;
      gt.refused = true;
      log("gate {} (unit {}): refused target {} m (outside [{}, {}] m or not finite)", gate + 1, unit, t,
          d.min_opening_m, d.max_opening_m);
      return hal::mb::kExIllegalValue;
    }
    wrote = true;
    return 0;
  };
  const std::size_t len =
      hal::mb::respond(hal::mb::RegisterTable{gt.ir.data(), static_cast<int>(gt.ir.size()), gt.hr.data(),
                                              static_cast<int>(gt.hr.size())},
                       pdu, n, out, check);
  const bool write_fc = n > 0 && (pdu[0] == hal::mb::kFcWriteSingle || pdu[0] == hal::mb::kFcWriteMultiple);
  if ((out[0] & 0x80U) != 0) {
    if (write_fc && !counted) ++c.modbus_rejected;  // malformed
    return len;
  }
  if (!wrote) return len;
  ++c.modbus_writes;
  gt.last_write_ns = mono_ns();
  gt.armed = true;
  if (gt.local || gt.sim_local) return len;  // local/manual: the write is stored, not obeyed
  const std::uint16_t ctl = hal::canonical_control(gp, gt.hr[us(gp.control.address)]);
  take_command_locked(gate, hal::decode_field(gp.target, gt.hr.data(), whole, codec::WordOrder::kHighFirst),
                      ctl);
  ++gt.echo;
  if (gt.los) {
    gt.los = false;
    log("gate {} (unit {}): write received, loss-of-signal stop cleared", gate + 1, unit);
  }
  apply_gates_locked();
  refresh_gate_regs_locked();
  return len;
}

void Rig::take_command_locked(int g, double target_m, std::uint16_t control) {
  Gate& gt = gates[us(g)];
  // No target (CAN control bit 2): hold here -- the drive's own position becomes its target.
  const bool hold_here = (control & codec::kCtlNoTarget) != 0 || !std::isfinite(target_m);
  gt.target_m = hold_here ? sim->gate_position_m(g) : target_m;
  if (hold_here && !gt.no_target)
    log("gate {}: halt without a target: holds at {:.4f} m", g + 1, gt.target_m);
  gt.no_target = hold_here;
  gt.enable = (control & codec::kCtlEnable) != 0;
  gt.halt = (control & codec::kCtlHalt) != 0;
  gt.refused = false;
  const bool reset = (control & codec::kCtlFaultReset) != 0;
  // A drive clears its latched fault on the reset bit's rising edge, unless the cause persists.
  if (reset && !gt.reset && gt.fault) {
    if (gt.fault_persists) {
      log("gate {}: fault reset received; the fault persists (its cause is still there)", g + 1);
    } else {
      gt.fault = false;
      log("gate {}: fault reset received: fault cleared", g + 1);
    }
  }
  gt.reset = reset;
}

namespace {
template <class Profile>
int table_size(const Profile& p, hal::RegTable t, std::initializer_list<const hal::RegField*> fields) {
  (void)p;
  int n = 0;
  for (const hal::RegField* f : fields)
    if (f->present && f->table == t) n = std::max(n, f->address + f->width());
  return n;
}
}  // namespace

void Rig::size_registers() {
  const auto& sp = sensor_profile;
  const auto& gp = gate_profile;
  for (Sensor& s : sensors) {
    s.ir.assign(us(table_size(sp, hal::RegTable::kInput, {&sp.level, &sp.status, &sp.counter})), 0);
    s.hr.assign(us(table_size(sp, hal::RegTable::kHolding, {&sp.level, &sp.status, &sp.counter})), 0);
  }
  for (Gate& g : gates) {
    g.ir.assign(us(table_size(gp, hal::RegTable::kInput, {&gp.position, &gp.status, &gp.echo})), 0);
    g.hr.assign(us(table_size(gp, hal::RegTable::kHolding,
                              {&gp.target, &gp.control, &gp.position, &gp.status, &gp.echo})),
                0);
    (void)hal::encode_field(gp.target, g.target_m, g.hr.data(), hal::RegSpan{0, 65536},
                            codec::WordOrder::kHighFirst);
  }
}

void Rig::modbus_los_locked(std::int64_t now) {
  if (gates_mode != GatesMode::kModbus) return;
  const auto timeout = static_cast<std::int64_t>(o.los_timeout_s * 1e9);
  for (int g = 0; g < n_gates(); ++g) {
    Gate& gt = gates[us(g)];
    if (gt.armed && !gt.los && now - gt.last_write_ns > timeout) {
      gt.los = true;
      ++c.los_stops;
      apply_gates_locked();
      log("gate {} (unit {}): no write for {:.2f} s: loss of signal, motor stopped at {:.4f} m", g + 1,
          gt.unit, sec(now - gt.last_write_ns), sim->gate_position_m(g));
    }
  }
}

std::string Rig::status_line_locked() {
  std::string s = fmt::format("ok t={:.1f} levels=", sim->time_s());
  for (int p = 0; p < n_pools(); ++p) s += fmt::format("{}{:.4f}", p ? "," : "", sim->true_level_m(p));
  s += " sensors=";
  for (int p = 0; p < n_pools(); ++p) {
    const Sensor& x = sensors[us(p)];
    s += fmt::format("{}{}:{}{}", p ? "," : "", x.unit, sensor_mode_name(x.mode),
                     silent_units.count(x.unit) ? "/silent" : "");
  }
  s += " gates=";
  for (int g = 0; g < n_gates(); ++g) s += fmt::format("{}{:.4f}", g ? "," : "", sim->gate_position_m(g));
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

std::string Rig::control_command(const std::string& line) {
  const std::vector<std::string> w = split_words(line);
  if (w.empty()) return "error empty command";
  std::lock_guard<std::mutex> lk(mu);
  const std::string& cmd = w[0];
  if (cmd == "time" && w.size() == 1)
    return fmt::format("ok plant_s={:.3f} wall_s={:.3f} scale={}", sim->time_s(), sec(mono_ns() - t0_ns),
                       o.time_scale);
  if (cmd == "status" && w.size() == 1) return status_line_locked();
  if (cmd == "help")
    return "ok commands: sensor I stuck|nan|range|silent|fault|ok; gate I "
           "stall|local|remote|fault|fault-persistent|unreadable|ok; "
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
      gt.fault_persists = false;
    } else if (a == "fault-persistent") {
      gt.fault = true;
      gt.fault_persists = true;
    } else if (a == "unreadable") {
      gt.unreadable = true;
    } else if (a == "ok") {
      gt.stall = gt.fault = gt.fault_persists = gt.unreadable = false;
    } else {
      return fmt::format(
          "error gate action '{}' not one of stall, local, remote, fault, fault-persistent, unreadable, ok",
          a);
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
    if (!formats::parse_real(w[1], &s) || s < 0.0 || s > 3600.0)
      return fmt::format("error bus-off: '{}' is not a number of seconds in [0, 3600]", w[1]);
    bus_off_request_s = s;
    log("fault injection: CAN bus-off for {:.2f} s", s);
    return fmt::format("ok bus-off {}", s);
  }
  return fmt::format("error unknown command '{}' (try help)", line);
}

// ---------------------------------------------------------------------------------------------
// plant thread
void plant_thread(Rig& r) {
  const double h = r.sim->step_s();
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
        for (int g = 0; g < r.n_gates(); ++g) before[us(g)] = r.sim->gate_position_m(g);
        r.sim->advance();
        if (const char* why = r.sim->fatal_error()) {
          // The hydraulic plant refused to go on (dry pool, near-critical flow, no convergence): the
          // devices stop measuring and the rig exits 3 rather than serve made-up levels.
          r.log("the plant refused to go on: {}; stopping", why);
          r.failed.store(true);
          r.done.store(true);
          break;
        }
        ++r.steps;
        for (int g = 0; g < r.n_gates(); ++g)
          r.gates[us(g)].moved = r.sim->gate_position_m(g) != before[us(g)];
        r.plant_s.store(r.sim->time_s());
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

}  // namespace acequia::rig
