#include "acequia/hal/field.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <chrono>
#include <thread>

#include "acequia/hal/command_box.hpp"

namespace acequia::hal {
namespace {
using acequia::us;
std::string health_text(const DeviceHealth& h) {
  return fmt::format(
      "ok {} timeouts {} exceptions {} bad replies {} bad values {} link errors {} echo errors {} writes {} "
      "write errors {}",
      h.ok, h.timeouts, h.exceptions, h.bad_replies, h.bad_values, h.link_errors, h.echo_errors, h.writes,
      h.write_errors);
}
// Replies a link refused, in all and per check ("replies refused 3 (unit id 2, length 1)").
std::string refusals_text(const std::array<std::uint64_t, kReplyCheckKinds>& r) {
  std::uint64_t total = 0;
  std::string kinds;
  for (std::size_t k = 0; k < kReplyCheckKinds; ++k) {
    const auto c = static_cast<ReplyCheck>(k);
    if (!reply_refused(c) || r[k] == 0) continue;
    total += r[k];
    kinds += fmt::format("{}{} {}", kinds.empty() ? "" : ", ", reply_check_name(c), r[k]);
  }
  return fmt::format(", replies refused {}{}", total, kinds.empty() ? "" : " (" + kinds + ")");
}
}  // namespace

FieldHal::FieldHal(FieldHalConfig cfg)
    : cfg_(std::move(cfg)), owning_(true), n_pools_(cfg_.n_pools), n_gates_(cfg_.n_gates), clock_(&mono_ns) {}

FieldHal::FieldHal(int n_pools, int n_gates, LevelSource& levels, GateBackend& gates,
                   std::int64_t (*clock)() noexcept)
    : n_pools_(n_pools), n_gates_(n_gates), levels_(&levels), gates_(&gates), clock_(clock) {}

FieldHal::~FieldHal() {
  on_shutdown();
}

bool FieldHal::on_configure(std::string* err) {
  if (!owning_ || configured_) return true;
  ModbusLinkConfig sc = cfg_.sensors;
  if (cfg_.gates_on_modbus && cfg_.gates_share_sensor_link) {
    sc.n_gates = cfg_.gates_modbus.n_gates;
    sc.gate_unit = cfg_.gates_modbus.gate_unit;
    sc.gate_min_m = cfg_.gates_modbus.gate_min_m;
    sc.gate_max_m = cfg_.gates_modbus.gate_max_m;
  }
  auto make_io = cfg_.make_modbus_io ? cfg_.make_modbus_io
                                     : [](const ModbusEndpoint& e) { return make_libmodbus_io(e); };
  links_.push_back(std::make_unique<ModbusLink>(sc, make_io(sc.endpoint)));
  sensor_link_ = links_.back().get();
  levels_ = sensor_link_;
  if (cfg_.gates_on_modbus) {
    if (cfg_.gates_share_sensor_link) {
      gate_link_ = sensor_link_;
    } else {
      links_.push_back(std::make_unique<ModbusLink>(cfg_.gates_modbus, make_io(cfg_.gates_modbus.endpoint)));
      gate_link_ = links_.back().get();
    }
    gates_ = gate_link_;
  } else {
    const CanGatesConfig& cc = cfg_.gates_can;
    std::vector<std::uint32_t> ids;
    for (int g = 0; g < cc.n_gates; ++g) {
      ids.push_back(codec::kCobStatus + static_cast<std::uint32_t>(cc.node[us(g)]));
      ids.push_back(codec::kCobHeartbeat + static_cast<std::uint32_t>(cc.node[us(g)]));
    }
    std::unique_ptr<CanPort> port;
    if (cfg_.open_can) {
      port = cfg_.open_can(cc.interface, ids, err);
    } else {
      auto bus = std::make_unique<CanBus>();
      if (bus->open(cc.interface, ids, err)) port = std::move(bus);
    }
    if (!port) {
      *err = "CAN " + *err;
      links_.clear();
      return false;
    }
    can_ = std::make_unique<CanGates>(cc, std::move(port));
    can_->start(mono_ns());
    gates_ = can_.get();
  }
  for (auto& l : links_) l->start();
  configured_ = true;
  return true;
}

bool FieldHal::wait_ready(double timeout_s, bool gates_only, std::string* missing) {
  const std::int64_t end = mono_ns() + static_cast<std::int64_t>(timeout_s * 1e9);
  InputFrame in;
  for (;;) {
    (void)read_inputs(in);
    std::string m;
    // A device that answers with absurd values says what to check (word order, scale).
    auto problem = [](const std::string& pr) { return pr.empty() ? std::string() : " (" + pr + ")"; };
    for (int p = 0; p < (gates_only ? 0 : n_pools_); ++p)
      if (in.levels[us(p)].quality != Quality::kGood)
        m += (m.empty() ? "" : ", ") + sensor_name(p) +
             (sensor_link_ ? problem(sensor_link_->sensor_problem(p)) : "");
    for (int g = 0; g < n_gates_; ++g)
      if (in.gates[us(g)].quality != Quality::kGood)
        m +=
            (m.empty() ? "" : ", ") + gate_name(g) + (gate_link_ ? problem(gate_link_->gate_problem(g)) : "");
    if (m.empty()) return true;
    if (mono_ns() > end) {
      *missing = m;
      return false;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
}

bool FieldHal::on_activate(double timeout_s, std::string* err) {
  std::string missing;
  if (wait_ready(timeout_s, false, &missing)) return true;
  *err = fmt::format("no good reading within {} s from {}", timeout_s, missing);
  return false;
}

bool FieldHal::wait_for_gates(double timeout_s, std::string* missing) {
  return wait_ready(timeout_s, true, missing);
}

bool FieldHal::on_deactivate(double timeout_s, std::string* err) {
  enter_safe_state();
  bool sent = true;
  if (can_)
    sent = can_->wait_sent(timeout_s);
  else if (gate_link_ != nullptr)
    sent = gate_link_->wait_written(timeout_s);
  if (!sent)
    *err = fmt::format("the halt was not confirmed sent to every gate within {} s (link down?)", timeout_s);
  return sent;
}

void FieldHal::on_shutdown() noexcept {
  if (!owning_) return;
  if (can_) can_->stop();
  for (auto& l : links_) l->stop();
}

std::string FieldHal::sensor_name(int p) const {
  if (!owning_) return fmt::format("level sensor {}", p + 1);
  return fmt::format("level sensor {} (unit {})", p + 1, cfg_.sensors.sensor_unit[us(p)]);
}

std::string FieldHal::gate_name(int g) const {
  if (!owning_) return fmt::format("gate {}", g + 1);
  if (cfg_.gates_on_modbus)
    return fmt::format("gate {} (unit {})", g + 1, cfg_.gates_modbus.gate_unit[us(g)]);
  return fmt::format("gate {} (node {})", g + 1, cfg_.gates_can.node[us(g)]);
}

std::vector<DeviceDiagnostic> FieldHal::diagnostics() const {
  std::vector<DeviceDiagnostic> out;
  if (!owning_ || !configured_) return out;
  const std::int64_t now = clock_();
  auto with_problem = [](const std::string& text, const std::string& problem) {
    return problem.empty() ? text : text + "; " + problem;
  };
  for (int p = 0; p < n_pools_; ++p)
    out.push_back({sensor_name(p), levels_->level(p, now).quality,
                   with_problem(health_text(sensor_link_->sensor_health(p)), sensor_link_->sensor_problem(p)),
                   false, 0, -1.0});
  for (int g = 0; g < n_gates_; ++g) {
    const DeviceHealth h = gate_link_ != nullptr ? gate_link_->gate_health(g) : can_->gate_health(g);
    out.push_back(
        {gate_name(g), gates_->gate(g, now).quality,
         with_problem(health_text(h), gate_link_ != nullptr ? gate_link_->gate_problem(g) : std::string()),
         false, 0, -1.0});
  }
  for (const auto& l : links_)
    out.push_back(
        {"link " + l->config().endpoint.key(), l->connected() ? Quality::kGood : Quality::kBad,
         fmt::format("{}, connection failures {}{}{}", l->connected() ? "connected" : "DOWN", l->reconnects(),
                     refusals_text(l->reply_refusals()), l->connected() ? "" : " (" + l->last_error() + ")"),
         true, l->losses(), l->last_outage_s()});
  if (can_) {
    const auto b = can_->bus_health();
    out.push_back(
        {"CAN " + cfg_.gates_can.interface, b.up ? Quality::kGood : Quality::kBad,
         fmt::format("{} bus-off {} restarted {} warnings {} passive {} other errors {} unknown frames {} "
                     "tx rejected {} interface lost {}",
                     b.up ? "up" : "DOWN", b.bus_off, b.restarted, b.warnings, b.passive, b.other_errors,
                     b.unknown_frames, b.tx_rejected, b.link_down),
         true, b.bus_off + b.link_down, -1.0});
  }
  return out;
}

Status FieldHal::read_inputs(InputFrame& in) noexcept {
  const std::int64_t now = clock_();
  in.stamp_ns = to_loop(now);
  if (levels_ == nullptr || gates_ == nullptr) return Status::kError;  // not configured
  int bad = 0;
  for (int p = 0; p < n_pools_; ++p) {
    LevelSample& l = in.levels[us(p)];
    l = levels_->level(p, now);
    l.stamp_ns = to_loop(l.stamp_ns);
    if (l.quality == Quality::kBad) ++bad;
  }
  for (int g = 0; g < n_gates_; ++g) {
    GateSample& s = in.gates[us(g)];
    s = gates_->gate(g, now);
    s.stamp_ns = to_loop(s.stamp_ns);
    if (s.quality == Quality::kBad) ++bad;
  }
  ++health_.reads;
  if (bad == n_pools_ + n_gates_) {
    ++health_.read_errors;
    return Status::kError;  // nothing at all from the field: the loop counts it, the supervisor acts
  }
  return bad > 0 ? Status::kDegraded : Status::kOk;
}

Status FieldHal::write_outputs(const OutputFrame& out) noexcept {
  if (gates_ == nullptr) return Status::kError;
  bool ok = true;
  gates_->loop_alive(clock_());
  for (int g = 0; g < n_gates_; ++g) ok = gates_->command(g, out.gates[us(g)]) && ok;
  ++health_.writes;
  if (!ok) ++health_.write_errors;
  return ok ? Status::kOk : Status::kDegraded;
}

}  // namespace acequia::hal
