#include "acequia/runtime/field_setup.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>
#include <time.h>

#include <arpa/inet.h>

#include <chrono>
#include <span>

#include <thread>
#include "acequia/formats/device_profile_file.hpp"
#include "acequia/formats/params.hpp"

namespace acequia::runtime {
namespace {
using acequia::us;

using formats::Param;
using formats::ParamType;
using F = FieldConfig;

// The Modbus settings of one side (sensors, or gates on Modbus): one descriptor table, instantiated
// for each side of FieldConfig.
// The wire: where the devices are and how to reach them.
template <ModbusSide FieldConfig::*Side>
std::vector<Param<F>> modbus_endpoint_params() {
  using P = Param<F>;
  return {
      P{.key = "transport",
        .type = ParamType::kChoice,
        .doc = "Modbus TCP or RTU (RS-485/RS-232)",
        .choices = "tcp|rtu",
        .get_choice = [](const F& f) { return static_cast<int>((f.*Side).endpoint.transport); },
        .set_choice = [](F& f, int i) { (f.*Side).endpoint.transport = static_cast<hal::Transport>(i); }},
      P{.key = "host",
        .type = ParamType::kString,
        .doc = "tcp: the devices' IPv4 address",
        .string = [](F& f) -> std::string& { return (f.*Side).endpoint.host; }},
      P{.key = "port",
        .type = ParamType::kInt,
        .min = 1,
        .max = 65535,
        .doc = "tcp: TCP port",
        .int32 = [](F& f) -> int& { return (f.*Side).endpoint.port; }},
      P{.key = "device",
        .type = ParamType::kString,
        .doc = "rtu: the serial device (/dev/ttyUSB0, ...)",
        .string = [](F& f) -> std::string& { return (f.*Side).endpoint.device; }},
      P{.key = "baud",
        .type = ParamType::kInt,
        .unit = "bit/s",
        .min = 1200,
        .max = 115200,
        .doc = "rtu: a standard rate (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)",
        .int32 = [](F& f) -> int& { return (f.*Side).endpoint.baud; }},
      P{.key = "parity",
        .type = ParamType::kChoice,
        .doc = "rtu: parity",
        .choices = "none|even|odd",
        .get_choice =
            [](const F& f) {
              const char c = (f.*Side).endpoint.parity;
              return c == 'E' ? 1 : c == 'O' ? 2 : 0;
            },
        .set_choice = [](F& f, int i) { (f.*Side).endpoint.parity = i == 1   ? 'E'
                                                                    : i == 2 ? 'O'
                                                                             : 'N'; }},
      P{.key = "data_bits",
        .type = ParamType::kInt,
        .min = 7,
        .max = 8,
        .doc = "rtu: data bits",
        .int32 = [](F& f) -> int& { return (f.*Side).endpoint.data_bits; }},
      P{.key = "stop_bits",
        .type = ParamType::kInt,
        .min = 1,
        .max = 2,
        .doc = "rtu: stop bits",
        .int32 = [](F& f) -> int& { return (f.*Side).endpoint.stop_bits; }},
      P{.key = "rs485",
        .type = ParamType::kBool,
        .doc = "rtu: put the port in RS-485 mode (TIOCSRS485)",
        .boolean = [](F& f) -> bool& { return (f.*Side).endpoint.rs485; }},
  };
}

// The devices on that wire and how they are polled.
template <ModbusSide FieldConfig::*Side>
std::vector<Param<F>> modbus_device_params() {
  using P = Param<F>;
  return {
      P{.key = "unit_ids",
        .type = ParamType::kIntList,
        .min = 1,
        .max = 247,
        .doc = "the Modbus unit of each device, in pool (sensors) or gate (gates) order",
        .ints = [](F& f) -> std::vector<int>& { return (f.*Side).unit_ids; },
        .required = true},
      P{.key = "word_order",
        .type = ParamType::kChoice,
        .doc = "32-bit values: which register holds the high word",
        .choices = "high-first|low-first",
        .get_choice = [](const F& f) { return static_cast<int>((f.*Side).word_order); },
        .set_choice = [](F& f, int i) { (f.*Side).word_order = static_cast<hal::codec::WordOrder>(i); }},
      P{.key = "poll_period_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.005,
        .max = 10.0,
        .doc = "every device is read (and every gate written) this often",
        .real = [](F& f) -> double& { return (f.*Side).poll_period_s; }},
      P{.key = "response_timeout_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.005,
        .max = 10.0,
        .doc = "a request not answered within this long has timed out",
        .real = [](F& f) -> double& { return (f.*Side).endpoint.response_timeout_s; }},
      P{.key = "byte_timeout_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.001,
        .max = 5.0,
        .doc = "longest gap between the bytes of one reply",
        .real = [](F& f) -> double& { return (f.*Side).endpoint.byte_timeout_s; }},
      P{.key = "retries",
        .type = ParamType::kInt,
        .min = 0,
        .max = 5,
        .doc = "retries of a timed-out request",
        .int32 = [](F& f) -> int& { return (f.*Side).retries; }},
      P{.key = "reconnect_max_backoff_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.1,
        .max = 300.0,
        .doc = "a lost link is reconnected with exponential backoff up to this",
        .real = [](F& f) -> double& { return (f.*Side).reconnect_max_backoff_s; }},
      P{.key = "uncertain_after_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 60.0,
        .doc = "a device's last good reply older than this: quality uncertain",
        .real = [](F& f) -> double& { return (f.*Side).uncertain_after_s; }},
      P{.key = "profile",
        .type = ParamType::kPath,
        .doc = "the devices' register map, a device profile file (deploy/devices/; empty: acequia's own map)",
        .string = [](F& f) -> std::string& { return (f.*Side).profile; }},
      P{.key = "bad_after_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 600.0,
        .doc = "... older than this: quality bad",
        .real = [](F& f) -> double& { return (f.*Side).bad_after_s; }},
  };
}

template <ModbusSide FieldConfig::*Side>
std::vector<Param<F>> modbus_params() {
  std::vector<Param<F>> all = modbus_endpoint_params<Side>();
  std::vector<Param<F>> devices = modbus_device_params<Side>();
  all.insert(all.end(), devices.begin(), devices.end());
  return all;
}

const Param<F> kGateBus = {.key = "bus",
                           .type = ParamType::kChoice,
                           .doc = "the gate actuators' bus",
                           .choices = "can|modbus",
                           .get_choice = [](const F& f) { return static_cast<int>(f.gate_bus); },
                           .set_choice = [](F& f, int i) { f.gate_bus = static_cast<GateBus>(i); }};

std::vector<Param<F>> can_gate_params() {
  using P = Param<F>;
  return {
      kGateBus,
      P{.key = "node_ids",
        .type = ParamType::kIntList,
        .min = 1,
        .max = 127,
        .doc = "the CANopen node id of each gate's actuator, in gate order",
        .ints = [](F& f) -> std::vector<int>& { return f.node_ids; },
        .required = true},
      P{.key = "controller_node",
        .type = ParamType::kInt,
        .min = 1,
        .max = 127,
        .doc = "this controller's node id: its heartbeat is 0x700 + controller_node",
        .int32 = [](F& f) -> int& { return f.gates_can.controller_node; }},
      P{.key = "heartbeat_period_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 60.0,
        .doc = "this controller's heartbeat period",
        .real = [](F& f) -> double& { return f.gates_can.heartbeat_period_s; }},
      P{.key = "heartbeat_timeout_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 60.0,
        .doc = "an actuator whose heartbeat is older than this is bad",
        .real = [](F& f) -> double& { return f.gates_can.heartbeat_timeout_s; }},
      P{.key = "status_timeout_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 60.0,
        .doc = "an actuator whose status is older than this is bad",
        .real = [](F& f) -> double& { return f.gates_can.status_timeout_s; }},
      P{.key = "echo_timeout_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 60.0,
        .doc = "a command not echoed in the status within this long is an echo error",
        .real = [](F& f) -> double& { return f.gates_can.echo_timeout_s; }},
      P{.key = "command_refresh_s",
        .type = ParamType::kReal,
        .unit = "s",
        .min = 0.01,
        .max = 60.0,
        .doc = "a command is re-sent at least this often",
        .real = [](F& f) -> double& { return f.gates_can.command_refresh_s; }},
  };
}

std::vector<Param<F>> modbus_gate_params() {
  auto v = modbus_params<&FieldConfig::gates_modbus>();
  v.insert(v.begin(), kGateBus);
  return v;
}

void check_modbus(const formats::TomlReader& r, const toml::table& t, const std::string& where,
                  const ModbusSide& m) {
  // Keys of the other transport are refused, not silently ignored.
  const bool rtu = m.endpoint.transport == hal::Transport::kRtu;
  static const std::vector<std::string> kTcpOnly = {"host", "port"};
  static const std::vector<std::string> kRtuOnly = {"device",    "baud",      "parity",
                                                    "data_bits", "stop_bits", "rs485"};
  for (const auto& k : rtu ? kTcpOnly : kRtuOnly)
    if (t.contains(k))
      r.fail(formats::join_key(where, k),
             fmt::format("does not apply to transport = \"{}\"", rtu ? "rtu" : "tcp"));
  if (!rtu) {
    in_addr a{};
    if (inet_pton(AF_INET, m.endpoint.host.c_str(), &a) != 1)
      r.fail(formats::join_key(where, "host"),
             fmt::format("must be an IPv4 address, got '{}'", m.endpoint.host));
  } else {
    if (!t.contains("device")) r.fail(formats::join_key(where, "device"), "is missing (transport = \"rtu\")");
    bool std_baud = false;
    for (int b : {1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200})
      std_baud = std_baud || b == m.endpoint.baud;
    if (!std_baud)
      r.fail(formats::join_key(where, "baud"),
             fmt::format("must be a standard rate (1200..115200), got {}", m.endpoint.baud));
  }
  for (std::size_t i = 0; i < m.unit_ids.size(); ++i)
    for (std::size_t j = 0; j < i; ++j)
      if (m.unit_ids[i] == m.unit_ids[j])
        r.fail(formats::join_key(where, "unit_ids"), fmt::format("unit {} is listed twice", m.unit_ids[i]));
  if (m.uncertain_after_s < m.poll_period_s)
    r.fail(formats::join_key(where, "uncertain_after_s"),
           fmt::format("{} s is shorter than poll_period_s ({} s): every sample would look old between polls",
                       m.uncertain_after_s, m.poll_period_s));
  if (m.bad_after_s < m.uncertain_after_s)
    r.fail(formats::join_key(where, "bad_after_s"), "must not be shorter than uncertain_after_s");
}

hal::ModbusLinkConfig link_config(const ModbusSide& m) {
  hal::ModbusLinkConfig c;
  static_cast<hal::ModbusPolling&>(c) = m;  // the polling settings, one definition
  return c;
}
}  // namespace

// A profile file's own errors, told as the configuration's key that named it.
template <class Load>
auto load_profile(const formats::TomlReader& r, const char* key, Load&& load) {
  try {
    return load();
  } catch (const formats::ConfigError& e) {
    throw formats::ConfigError(fmt::format("{}: {} names {}", r.path(), key, e.what()));
  }
}

const char* gate_bus_name(GateBus b) noexcept {
  return b == GateBus::kModbus ? "modbus" : "can";
}

FieldConfig parse_field(const formats::TomlReader& r, const toml::table& hal,
                        const std::string& can_interface) {
  FieldConfig f;
  const toml::table& s = r.table(hal, "sensors", "hal");
  const auto sp = modbus_params<&FieldConfig::sensors>();
  formats::read_params(r, &s, "hal.sensors", std::span<const Param<F>>(sp), &f);
  check_modbus(r, s, "hal.sensors", f.sensors);
  if (!f.sensors.profile.empty())
    f.sensor_profile = load_profile(r, "hal.sensors.profile",
                                    [&] { return formats::load_sensor_profile(f.sensors.profile); });
  const toml::table& g = r.table(hal, "gates", "hal");
  // The bus says which table describes the rest (each table reads and checks `bus` itself).
  if (r.string_or(g, "bus", "hal.gates", "can") == "modbus") {
    const auto gp = modbus_gate_params();
    formats::read_params(r, &g, "hal.gates", std::span<const Param<F>>(gp), &f);
    check_modbus(r, g, "hal.gates", f.gates_modbus);
    if (!f.gates_modbus.profile.empty())
      f.gate_profile = load_profile(r, "hal.gates.profile",
                                    [&] { return formats::load_gate_profile(f.gates_modbus.profile); });
  } else {
    const auto gp = can_gate_params();
    formats::read_params(r, &g, "hal.gates", std::span<const Param<F>>(gp), &f);
    f.gates_can.interface = can_interface;
    for (std::size_t i = 0; i < f.node_ids.size(); ++i)
      for (std::size_t j = 0; j < i; ++j)
        if (f.node_ids[i] == f.node_ids[j])
          r.fail("hal.gates.node_ids", fmt::format("node {} is listed twice", f.node_ids[i]));
    for (int n : f.node_ids)
      if (n == f.gates_can.controller_node)
        r.fail("hal.gates.controller_node", fmt::format("{} is also a gate's node id", n));
  }
  return f;
}

std::vector<formats::SectionDoc> field_reference_sections() {
  std::vector<formats::SectionDoc> out;
  const auto sp = modbus_params<&FieldConfig::sensors>();
  out.push_back(formats::describe_params<F>(
      "hal.sensors",
      "kind = \"field\": the level sensors, one per pool, on one Modbus link (keys of the other "
      "transport are refused).",
      std::span<const Param<F>>(sp)));
  const auto cp = can_gate_params();
  out.push_back(formats::describe_params<F>(
      "hal.gates",
      "kind = \"field\", bus = \"can\" (the default): the gate actuators, CANopen-style, on the "
      "[can] interface.",
      std::span<const Param<F>>(cp)));
  const auto mp = modbus_gate_params();
  F modbus_default;
  modbus_default.gate_bus = GateBus::kModbus;
  out.push_back(formats::describe_params<F>(
      "hal.gates",
      "kind = \"field\", bus = \"modbus\": the gate actuators on Modbus (on the sensors' link "
      "when the endpoint is the same: then every link setting must match hal.sensors').",
      std::span<const Param<F>>(mp), modbus_default));
  return out;
}

void check_field(const formats::TomlReader& r, const FieldConfig& f, const control::PlantModel& site,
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
  if (f.gate_bus == GateBus::kModbus) {
    poll_ok(f.gates_modbus, "hal.gates.poll_period_s");
    if (f.gates_modbus.endpoint.key() == f.sensors.endpoint.key()) {
      // One link, one poller: its settings are the sensors'; the gates' must say the same.
      const auto& a = f.sensors;
      const auto& b = f.gates_modbus;
      // One link, one poller: name the first setting that differs.
      const char* differs =
          a.endpoint.baud != b.endpoint.baud                               ? "baud"
          : a.endpoint.parity != b.endpoint.parity                         ? "parity"
          : a.endpoint.data_bits != b.endpoint.data_bits                   ? "data_bits"
          : a.endpoint.stop_bits != b.endpoint.stop_bits                   ? "stop_bits"
          : a.endpoint.rs485 != b.endpoint.rs485                           ? "rs485"
          : a.endpoint.response_timeout_s != b.endpoint.response_timeout_s ? "response_timeout_s"
          : a.endpoint.byte_timeout_s != b.endpoint.byte_timeout_s         ? "byte_timeout_s"
          : a.poll_period_s != b.poll_period_s                             ? "poll_period_s"
          : a.retries != b.retries                                         ? "retries"
          : a.word_order != b.word_order                                   ? "word_order"
          : a.reconnect_max_backoff_s != b.reconnect_max_backoff_s         ? "reconnect_max_backoff_s"
          : a.uncertain_after_s != b.uncertain_after_s                     ? "uncertain_after_s"
          : a.bad_after_s != b.bad_after_s                                 ? "bad_after_s"
                                                                           : nullptr;
      const bool same = differs == nullptr;
      if (!same)
        r.fail(fmt::format("hal.gates.{}", differs),
               fmt::format(
                   "differs from hal.sensors.{0}, but hal.gates shares the link {1} with hal.sensors (one "
                   "poller): a shared link has one {0}",
                   differs, a.endpoint.key()));
    }
  }
  if (static_cast<int>(f.sensors.unit_ids.size()) != site.n_pools)
    r.fail("hal.sensors.unit_ids", fmt::format("must name one sensor per pool of the site ({}), got {}",
                                               site.n_pools, f.sensors.unit_ids.size()));
  const std::size_t ng = f.gate_bus == GateBus::kCan ? f.node_ids.size() : f.gates_modbus.unit_ids.size();
  if (static_cast<int>(ng) != site.n_gates)
    r.fail(f.gate_bus == GateBus::kCan ? "hal.gates.node_ids" : "hal.gates.unit_ids",
           fmt::format("must name one actuator per gate of the site ({}), got {}", site.n_gates, ng));
  if (f.gate_bus == GateBus::kModbus && f.gates_modbus.endpoint.key() == f.sensors.endpoint.key())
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
  std::string out =
      fmt::format("sensors Modbus {} units [{}], profile {}, poll {} s", f.sensors.endpoint.key(),
                  ids(f.sensors.unit_ids), f.sensor_profile.name, f.sensors.poll_period_s);
  if (f.gate_bus == GateBus::kCan)
    out += fmt::format("; gates CAN {} nodes [{}], heartbeat timeout {} s", f.gates_can.interface,
                       ids(f.node_ids), f.gates_can.heartbeat_timeout_s);
  else
    out += fmt::format("; gates Modbus {} units [{}], profile {}", f.gates_modbus.endpoint.key(),
                       ids(f.gates_modbus.unit_ids), f.gate_profile.name);
  return out;
}

std::vector<std::string> field_warnings(const FieldConfig& f, const control::PlantModel& site,
                                        long can_restart_ms, double time_scale, double level_stale_s) {
  std::vector<std::string> out;
  const bool shared =
      f.gate_bus == GateBus::kModbus && f.gates_modbus.endpoint.key() == f.sensors.endpoint.key();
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
  // One silent device holds up every other read on its link by its timeouts, in wall time; the
  // supervisor judges staleness in plant time. Past half the stale window, one dead device can
  // make the healthy sensors on the link go stale (a bench at k x real time multiplies it by k).
  const double hold_s = (f.sensors.retries + 1) * f.sensors.endpoint.response_timeout_s;
  if (hold_s * time_scale > 0.5 * level_stale_s + 1e-9)
    out.push_back(fmt::format(
        "sensor link {}: one silent device holds up every other read on the link by {:.2f} s "
        "((retries+1) x response_timeout_s{}), more than half of supervision.level_stale_s ({} s): "
        "a single dead device can make the healthy sensors on the link go stale",
        f.sensors.endpoint.key(), hold_s,
        time_scale != 1.0 ? fmt::format(", {:.1f} s of plant time at {}x", hold_s * time_scale, time_scale)
                          : "",
        level_stale_s));
  if (f.gate_bus == GateBus::kModbus && !shared) check(f.gates_modbus, site.n_gates, "gate");
  if (f.gate_bus == GateBus::kCan && can_restart_ms == 0)
    out.push_back(fmt::format(
        "can.restart_ms = 0: after a bus-off the kernel does not restart {}, so the gates stay uncommanded "
        "(and stop on loss of the controller's heartbeat) until someone runs `ip link set {} type can "
        "restart`; 100 ms is the usual setting",
        f.gates_can.interface, f.gates_can.interface));
  return out;
}

hal::FieldHalConfig field_hal_config(const FieldConfig& f, const control::PlantModel& site,
                                     double loop_timeout_s, bool listen_only) {
  hal::FieldHalConfig c;
  c.n_pools = site.n_pools;
  c.n_gates = site.n_gates;
  c.sensors = link_config(f.sensors);
  c.sensors.loop_timeout_s = loop_timeout_s;
  c.sensors.n_sensors = site.n_pools;
  c.sensors.sensor_profile = f.sensor_profile;
  c.sensors.gate_profile = f.gate_profile;  // the gates' when they share this link
  for (int p = 0; p < site.n_pools; ++p) {
    c.sensors.sensor_unit[us(p)] = f.sensors.unit_ids[us(p)];
    c.sensors.sensor_min_m[us(p)] = site.pools[us(p)].sensor_min_m;
    c.sensors.sensor_max_m[us(p)] = site.pools[us(p)].sensor_max_m;
  }
  c.gates_on_modbus = f.gate_bus == GateBus::kModbus;
  c.gates_share_sensor_link = c.gates_on_modbus && f.gates_modbus.endpoint.key() == f.sensors.endpoint.key();
  if (c.gates_on_modbus) {
    c.gates_modbus = link_config(f.gates_modbus);
    c.gates_modbus.loop_timeout_s = loop_timeout_s;
    c.gates_modbus.n_gates = site.n_gates;
    c.gates_modbus.gate_profile = f.gate_profile;
    for (int g = 0; g < site.n_gates; ++g) {
      c.gates_modbus.gate_unit[us(g)] = f.gates_modbus.unit_ids[us(g)];
      c.gates_modbus.gate_min_m[us(g)] = site.gates[us(g)].min_opening_m;
      c.gates_modbus.gate_max_m[us(g)] = site.gates[us(g)].max_opening_m;
    }
  } else {
    c.gates_can = f.gates_can;
    c.gates_can.n_gates = site.n_gates;
    c.gates_can.loop_timeout_s = loop_timeout_s;
    c.gates_can.listen_only = listen_only;
    for (int g = 0; g < site.n_gates; ++g) {
      c.gates_can.node[us(g)] = f.node_ids[us(g)];
      c.gates_can.gate_min_m[us(g)] = site.gates[us(g)].min_opening_m;
      c.gates_can.gate_max_m[us(g)] = site.gates[us(g)].max_opening_m;
    }
  }
  return c;
}

}  // namespace acequia::runtime
