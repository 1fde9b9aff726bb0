#include "acequia/runtime/field_setup.hpp"

#include <fmt/format.h>
#include <time.h>

#include <arpa/inet.h>

#include <chrono>
#include <thread>

namespace acequia::runtime {
namespace {
std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}

ModbusSide parse_modbus(const config::TomlReader& r, const toml::table& t, const std::string& where,
                        std::initializer_list<std::string_view> extra) {
  std::vector<std::string_view> keys = {"transport",
                                        "host",
                                        "port",
                                        "device",
                                        "baud",
                                        "parity",
                                        "data_bits",
                                        "stop_bits",
                                        "rs485",
                                        "unit_ids",
                                        "word_order",
                                        "poll_period_s",
                                        "response_timeout_s",
                                        "byte_timeout_s",
                                        "retries",
                                        "reconnect_max_backoff_s",
                                        "uncertain_after_s",
                                        "bad_after_s"};
  keys.insert(keys.end(), extra.begin(), extra.end());
  for (const auto& [k, v] : t) {
    (void)v;
    bool ok = false;
    for (auto a : keys) ok = ok || k.str() == a;
    if (!ok) r.fail(config::join_key(where, k.str()), "is not a known key");
  }
  ModbusSide m;
  auto& ep = m.endpoint;
  const std::string tr = r.string_or(t, "transport", where, "tcp");
  // Keys of the other transport are refused, not silently ignored.
  static const std::vector<std::string> kTcpOnly = {"host", "port"};
  static const std::vector<std::string> kRtuOnly = {"device",    "baud",      "parity",
                                                    "data_bits", "stop_bits", "rs485"};
  for (const auto& k : tr == "rtu" ? kTcpOnly : kRtuOnly)
    if (t.contains(k))
      r.fail(config::join_key(where, k), fmt::format("does not apply to transport = \"{}\"", tr));
  if (tr == "tcp") {
    ep.transport = hal::Transport::kTcp;
    ep.host = r.string_or(t, "host", where, "127.0.0.1");
    in_addr a{};
    if (inet_pton(AF_INET, ep.host.c_str(), &a) != 1)
      r.fail(config::join_key(where, "host"), fmt::format("must be an IPv4 address, got '{}'", ep.host));
    const long port = r.integer_or(t, "port", where, 502);
    if (port < 1 || port > 65535)
      r.fail(config::join_key(where, "port"), fmt::format("must be in 1..65535, got {}", port));
    ep.port = static_cast<int>(port);
  } else if (tr == "rtu") {
    ep.transport = hal::Transport::kRtu;
    ep.device = r.string(t, "device", where);
    const long baud = r.integer_or(t, "baud", where, 19200);
    bool std_baud = false;
    for (long b : {1200L, 2400L, 4800L, 9600L, 19200L, 38400L, 57600L, 115200L})
      std_baud = std_baud || b == baud;
    if (!std_baud)
      r.fail(config::join_key(where, "baud"),
             fmt::format("must be a standard rate (1200..115200), got {}", baud));
    ep.baud = static_cast<int>(baud);
    const std::string par = r.string_or(t, "parity", where, "none");
    if (par == "none")
      ep.parity = 'N';
    else if (par == "even")
      ep.parity = 'E';
    else if (par == "odd")
      ep.parity = 'O';
    else
      r.fail(config::join_key(where, "parity"), fmt::format("must be none, even or odd, got '{}'", par));
    const long db = r.integer_or(t, "data_bits", where, 8), sb = r.integer_or(t, "stop_bits", where, 1);
    if (db < 7 || db > 8)
      r.fail(config::join_key(where, "data_bits"), fmt::format("must be 7 or 8, got {}", db));
    if (sb < 1 || sb > 2)
      r.fail(config::join_key(where, "stop_bits"), fmt::format("must be 1 or 2, got {}", sb));
    ep.data_bits = static_cast<int>(db);
    ep.stop_bits = static_cast<int>(sb);
    ep.rs485 = r.boolean_or(t, "rs485", where, false);
  } else {
    r.fail(config::join_key(where, "transport"), fmt::format("must be tcp or rtu, got '{}'", tr));
  }
  for (long u : r.integers(t, "unit_ids", where)) {
    if (u < 1 || u > 247)
      r.fail(config::join_key(where, "unit_ids"), fmt::format("unit ids are 1..247, got {}", u));
    for (int o : m.unit_ids)
      if (o == u) r.fail(config::join_key(where, "unit_ids"), fmt::format("unit {} is listed twice", u));
    m.unit_ids.push_back(static_cast<int>(u));
  }
  const std::string wo = r.string_or(t, "word_order", where, "high-first");
  if (wo == "high-first")
    m.word_order = hal::codec::WordOrder::kHighFirst;
  else if (wo == "low-first")
    m.word_order = hal::codec::WordOrder::kLowFirst;
  else
    r.fail(config::join_key(where, "word_order"),
           fmt::format("must be high-first or low-first, got '{}'", wo));
  auto num = [&](const char* k, double def, double lo, double hi) {
    const double v = r.number_or(t, k, where, def);
    if (!(v >= lo && v <= hi))
      r.fail(config::join_key(where, k), fmt::format("must be in [{}, {}], got {}", lo, hi, v));
    return v;
  };
  m.poll_period_s = num("poll_period_s", 0.2, 0.005, 10.0);
  ep.response_timeout_s = num("response_timeout_s", 0.2, 0.005, 10.0);
  ep.byte_timeout_s = num("byte_timeout_s", 0.05, 0.001, 5.0);
  const long retries = r.integer_or(t, "retries", where, 1);
  if (retries < 0 || retries > 5)
    r.fail(config::join_key(where, "retries"), fmt::format("must be in 0..5, got {}", retries));
  m.retries = static_cast<int>(retries);
  m.reconnect_max_backoff_s = num("reconnect_max_backoff_s", 5.0, 0.1, 300.0);
  m.uncertain_after_s = num("uncertain_after_s", 1.0, 0.01, 60.0);
  m.bad_after_s = num("bad_after_s", 3.0, 0.01, 600.0);
  if (m.uncertain_after_s < m.poll_period_s)
    r.fail(config::join_key(where, "uncertain_after_s"),
           fmt::format("{} s is shorter than poll_period_s ({} s): every sample would look old between polls",
                       m.uncertain_after_s, m.poll_period_s));
  if (m.bad_after_s < m.uncertain_after_s)
    r.fail(config::join_key(where, "bad_after_s"), "must not be shorter than uncertain_after_s");
  return m;
}

hal::ModbusLinkConfig link_config(const ModbusSide& m) {
  hal::ModbusLinkConfig c;
  c.endpoint = m.endpoint;
  c.word_order = m.word_order;
  c.poll_period_s = m.poll_period_s;
  c.retries = m.retries;
  c.reconnect_max_backoff_s = m.reconnect_max_backoff_s;
  c.uncertain_after_s = m.uncertain_after_s;
  c.bad_after_s = m.bad_after_s;
  return c;
}
}  // namespace

FieldConfig parse_field(const config::TomlReader& r, const toml::table& hal,
                        const std::string& can_interface) {
  FieldConfig f;
  const toml::table& s = r.table(hal, "sensors", "hal");
  f.sensors = parse_modbus(r, s, "hal.sensors", {});
  const toml::table& g = r.table(hal, "gates", "hal");
  f.gate_bus = r.string_or(g, "bus", "hal.gates", "can");
  if (f.gate_bus == "modbus") {
    f.gates_modbus = parse_modbus(r, g, "hal.gates", {"bus"});
  } else if (f.gate_bus == "can") {
    r.allowed(g,
              {"bus", "node_ids", "controller_node", "heartbeat_period_s", "heartbeat_timeout_s",
               "status_timeout_s", "echo_timeout_s", "command_refresh_s"},
              "hal.gates");
    auto& c = f.gates_can;
    c.interface = can_interface;
    for (long n : r.integers(g, "node_ids", "hal.gates")) {
      if (n < 1 || n > 127)
        r.fail("hal.gates.node_ids", fmt::format("CANopen node ids are 1..127, got {}", n));
      for (int o : f.node_ids)
        if (o == n) r.fail("hal.gates.node_ids", fmt::format("node {} is listed twice", n));
      f.node_ids.push_back(static_cast<int>(n));
    }
    const long cn = r.integer_or(g, "controller_node", "hal.gates", 100);
    if (cn < 1 || cn > 127) r.fail("hal.gates.controller_node", fmt::format("must be in 1..127, got {}", cn));
    for (int n : f.node_ids)
      if (n == cn) r.fail("hal.gates.controller_node", fmt::format("{} is also a gate's node id", cn));
    c.controller_node = static_cast<int>(cn);
    auto num = [&](const char* k, double def) {
      const double v = r.number_or(g, k, "hal.gates", def);
      if (!(v >= 0.01 && v <= 60.0))
        r.fail(std::string("hal.gates.") + k, fmt::format("must be in [0.01, 60] s, got {}", v));
      return v;
    };
    c.heartbeat_period_s = num("heartbeat_period_s", 0.2);
    c.heartbeat_timeout_s = num("heartbeat_timeout_s", 0.6);
    c.status_timeout_s = num("status_timeout_s", 0.5);
    c.echo_timeout_s = num("echo_timeout_s", 0.5);
    c.command_refresh_s = num("command_refresh_s", 0.1);
  } else {
    r.fail("hal.gates.bus", fmt::format("must be can or modbus, got '{}'", f.gate_bus));
  }
  return f;
}

void check_field(const config::TomlReader& r, const FieldConfig& f, const control::PlantModel& site,
                 double sensor_period_s, double time_scale) {
  // Every sensor period must find a new sample: poll at least once per period (of wall time).
  const double period_wall = sensor_period_s / time_scale;
  auto poll_ok = [&](const ModbusSide& m, const char* key) {
    if (m.poll_period_s > period_wall + 1e-12)
      r.fail(key,
             fmt::format("{} s is longer than the loop's sensor period ({} s at time scale {}): the loop "
                         "would see the same sample twice and call the sensor stale",
                         m.poll_period_s, period_wall, time_scale));
  };
  poll_ok(f.sensors, "hal.sensors.poll_period_s");
  if (f.gate_bus == "modbus") {
    poll_ok(f.gates_modbus, "hal.gates.poll_period_s");
    if (f.gates_modbus.endpoint.key() == f.sensors.endpoint.key()) {
      // One link, one poller: its settings are the sensors'; the gates' must say the same.
      const auto& a = f.sensors;
      const auto& b = f.gates_modbus;
      const bool same =
          a.endpoint.baud == b.endpoint.baud && a.endpoint.parity == b.endpoint.parity &&
          a.endpoint.data_bits == b.endpoint.data_bits && a.endpoint.stop_bits == b.endpoint.stop_bits &&
          a.endpoint.rs485 == b.endpoint.rs485 &&
          a.endpoint.response_timeout_s == b.endpoint.response_timeout_s &&
          a.endpoint.byte_timeout_s == b.endpoint.byte_timeout_s && a.poll_period_s == b.poll_period_s &&
          a.retries == b.retries && a.word_order == b.word_order &&
          a.reconnect_max_backoff_s == b.reconnect_max_backoff_s &&
          a.uncertain_after_s == b.uncertain_after_s && a.bad_after_s == b.bad_after_s;
      if (!same)
        r.fail("hal.gates", fmt::format("shares the link {} with hal.sensors (one poller), so its link and "
                                        "timing settings must be the same as hal.sensors'",
                                        a.endpoint.key()));
    }
  }
  if (static_cast<int>(f.sensors.unit_ids.size()) != site.n_pools)
    r.fail("hal.sensors.unit_ids", fmt::format("must name one sensor per pool of the site ({}), got {}",
                                               site.n_pools, f.sensors.unit_ids.size()));
  const std::size_t ng = f.gate_bus == "can" ? f.node_ids.size() : f.gates_modbus.unit_ids.size();
  if (static_cast<int>(ng) != site.n_gates)
    r.fail(f.gate_bus == "can" ? "hal.gates.node_ids" : "hal.gates.unit_ids",
           fmt::format("must name one actuator per gate of the site ({}), got {}", site.n_gates, ng));
  if (f.gate_bus == "modbus" && f.gates_modbus.endpoint.key() == f.sensors.endpoint.key())
    for (int a : f.gates_modbus.unit_ids)
      for (int b : f.sensors.unit_ids)
        if (a == b)
          r.fail("hal.gates.unit_ids", fmt::format("unit {} is also a level sensor on the same link", a));
}

std::string describe_field(const FieldConfig& f) {
  auto ids = [](const std::vector<int>& v) {
    std::string s;
    for (int i : v) {
      if (!s.empty()) s += ",";
      s += std::to_string(i);
    }
    return s;
  };
  std::string out = fmt::format("sensors Modbus {} units [{}], poll {} s", f.sensors.endpoint.key(),
                                ids(f.sensors.unit_ids), f.sensors.poll_period_s);
  if (f.gate_bus == "can")
    out += fmt::format("; gates CAN {} nodes [{}], heartbeat timeout {} s", f.gates_can.interface,
                       ids(f.node_ids), f.gates_can.heartbeat_timeout_s);
  else
    out += fmt::format("; gates Modbus {} units [{}]", f.gates_modbus.endpoint.key(),
                       ids(f.gates_modbus.unit_ids));
  return out;
}

std::vector<std::string> field_warnings(const FieldConfig& f, const control::PlantModel& site,
                                        long can_restart_ms) {
  std::vector<std::string> out;
  const bool shared = f.gate_bus == "modbus" && f.gates_modbus.endpoint.key() == f.sensors.endpoint.key();
  auto check = [&](const ModbusSide& m, int devices, const char* what) {
    const double worst = devices * (m.retries + 1) * m.endpoint.response_timeout_s;
    if (worst > m.bad_after_s + 1e-9)
      out.push_back(
          fmt::format("{} link {}: with every one of its {} devices timing out, a cycle takes {:.2f} s "
                      "(devices x (retries+1) x response_timeout_s), longer than bad_after_s ({} s): one "
                      "dead device makes the healthy ones on the link go bad",
                      what, m.endpoint.key(), devices, worst, m.bad_after_s));
  };
  check(f.sensors, site.n_pools + (shared ? site.n_gates : 0), "sensor");
  if (f.gate_bus == "modbus" && !shared) check(f.gates_modbus, site.n_gates, "gate");
  if (f.gate_bus == "can" && can_restart_ms == 0)
    out.push_back(fmt::format(
        "can.restart_ms = 0: after a bus-off the kernel does not restart {}, so the gates stay uncommanded "
        "(and stop on loss of the controller's heartbeat) until someone runs `ip link set {} type can "
        "restart`; 100 ms is the usual setting",
        f.gates_can.interface, f.gates_can.interface));
  return out;
}

bool FieldRuntime::start(const FieldConfig& f, const control::PlantModel& site, std::string* err,
                         double loop_timeout_s, bool listen_only) {
  cfg_ = f;
  n_pools_ = site.n_pools;
  n_gates_ = site.n_gates;
  hal::ModbusLinkConfig sc = link_config(f.sensors);
  sc.loop_timeout_s = loop_timeout_s;
  sc.n_sensors = n_pools_;
  for (int p = 0; p < n_pools_; ++p) sc.sensor_unit[us(p)] = f.sensors.unit_ids[us(p)];
  const bool shared = f.gate_bus == "modbus" && f.gates_modbus.endpoint.key() == f.sensors.endpoint.key();
  auto fill_gates = [&](hal::ModbusLinkConfig& c) {
    c.n_gates = n_gates_;
    for (int g = 0; g < n_gates_; ++g) {
      c.gate_unit[us(g)] = f.gates_modbus.unit_ids[us(g)];
      c.gate_min_m[us(g)] = site.gates[us(g)].min_opening_m;
      c.gate_max_m[us(g)] = site.gates[us(g)].max_opening_m;
    }
  };
  if (shared) fill_gates(sc);
  links_.push_back(std::make_unique<hal::ModbusLink>(sc, hal::make_libmodbus_io(sc.endpoint)));
  sensor_link_ = links_.back().get();
  hal::GateBackend* gates = nullptr;
  if (f.gate_bus == "modbus") {
    if (shared) {
      gate_link_ = sensor_link_;
    } else {
      hal::ModbusLinkConfig gc = link_config(f.gates_modbus);
      gc.loop_timeout_s = loop_timeout_s;
      fill_gates(gc);
      links_.push_back(std::make_unique<hal::ModbusLink>(gc, hal::make_libmodbus_io(gc.endpoint)));
      gate_link_ = links_.back().get();
    }
    gates = gate_link_;
  } else {
    hal::CanGatesConfig cc = f.gates_can;
    cc.n_gates = n_gates_;
    cc.loop_timeout_s = loop_timeout_s;
    cc.listen_only = listen_only;
    std::vector<std::uint32_t> ids;
    for (int g = 0; g < n_gates_; ++g) {
      cc.node[us(g)] = f.node_ids[us(g)];
      cc.gate_min_m[us(g)] = site.gates[us(g)].min_opening_m;
      cc.gate_max_m[us(g)] = site.gates[us(g)].max_opening_m;
      ids.push_back(hal::codec::kCobStatus + static_cast<std::uint32_t>(cc.node[us(g)]));
      ids.push_back(hal::codec::kCobHeartbeat + static_cast<std::uint32_t>(cc.node[us(g)]));
    }
    auto bus = std::make_unique<hal::CanBus>();
    if (!bus->open(cc.interface, ids, err)) {
      *err = "CAN " + *err;
      return false;
    }
    can_ = std::make_unique<hal::CanGates>(cc, std::move(bus));
    can_->start(hal::mono_ns());
    gates = can_.get();
  }
  for (auto& l : links_) l->start();
  hal_ = std::make_unique<hal::FieldHal>(n_pools_, n_gates_, *sensor_link_, *gates, &hal::mono_ns);
  return true;
}

bool FieldRuntime::flush_commands(double timeout_s) {
  if (can_) return can_->wait_sent(timeout_s);
  return gate_link_ != nullptr && gate_link_->wait_written(timeout_s);
}

void FieldRuntime::stop() {
  if (can_) can_->stop();
  for (auto& l : links_) l->stop();
}

bool FieldRuntime::wait_ready(double timeout_s, std::string* missing, bool gates_only) {
  const std::int64_t end = hal::mono_ns() + static_cast<std::int64_t>(timeout_s * 1e9);
  hal::InputFrame in;
  for (;;) {
    (void)hal_->read_inputs(in);
    std::string m;
    for (int p = 0; p < (gates_only ? 0 : n_pools_); ++p)
      if (in.levels[us(p)].quality != hal::Quality::kGood)
        m += fmt::format("{}level sensor {} (unit {})", m.empty() ? "" : ", ", p + 1,
                         cfg_.sensors.unit_ids[us(p)]);
    for (int g = 0; g < n_gates_; ++g)
      if (in.gates[us(g)].quality != hal::Quality::kGood)
        m += fmt::format("{}gate {} ({} {})", m.empty() ? "" : ", ", g + 1,
                         cfg_.gate_bus == "can" ? "node" : "unit",
                         cfg_.gate_bus == "can" ? cfg_.node_ids[us(g)] : cfg_.gates_modbus.unit_ids[us(g)]);
    if (m.empty()) return true;
    if (hal::mono_ns() > end) {
      *missing = m;
      return false;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
}

std::vector<std::string> FieldRuntime::health_lines() const {
  std::vector<std::string> out;
  auto line = [](const std::string& what, const hal::DeviceHealth& h) {
    return fmt::format(
        "{}: ok {} timeouts {} exceptions {} bad replies {} bad values {} link errors {} echo errors {} "
        "writes {} "
        "write errors {}",
        what, h.ok, h.timeouts, h.exceptions, h.bad_replies, h.bad_values, h.link_errors, h.echo_errors,
        h.writes, h.write_errors);
  };
  for (int p = 0; p < n_pools_; ++p)
    out.push_back(line(fmt::format("level sensor {} (unit {})", p + 1, cfg_.sensors.unit_ids[us(p)]),
                       sensor_link_->sensor_health(p)));
  for (int g = 0; g < n_gates_; ++g) {
    if (gate_link_ != nullptr)
      out.push_back(line(fmt::format("gate {} (unit {})", g + 1, cfg_.gates_modbus.unit_ids[us(g)]),
                         gate_link_->gate_health(g)));
    else if (can_)
      out.push_back(
          line(fmt::format("gate {} (node {})", g + 1, cfg_.node_ids[us(g)]), can_->gate_health(g)));
  }
  for (const auto& l : links_)
    out.push_back(fmt::format("link {}: {}, connection failures {}{}", l->config().endpoint.key(),
                              l->connected() ? "connected" : "DOWN", l->reconnects(),
                              l->connected() ? "" : " (" + l->last_error() + ")"));
  if (can_) {
    const auto b = can_->bus_health();
    out.push_back(fmt::format(
        "CAN {}: {} bus-off {} restarted {} warnings {} passive {} other errors {} unknown frames {} "
        "tx rejected {} interface lost {}",
        cfg_.gates_can.interface, b.up ? "up" : "DOWN", b.bus_off, b.restarted, b.warnings, b.passive,
        b.other_errors, b.unknown_frames, b.tx_rejected, b.link_down));
  }
  return out;
}

}  // namespace acequia::runtime
