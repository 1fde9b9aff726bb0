// acequia-rig: the simulated PAC-UPC bench. Runs the canal plant (sim_hal::SimCanal) in real time
// (or k x real time) and exposes its field devices on real protocols -- level sensors on Modbus
// TCP/RTU, gate actuators on CAN (CANopen-style) or Modbus -- so the firmware, a separate process
// with its own field HAL, can be tested hardware-in-the-loop. Faults are injected through a Unix
// control socket. docs/RIG.md is the manual. This file is the command line and the wiring; the
// devices are in rig.cpp, the transports in rig_modbus.cpp, rig_can.cpp and rig_control.cpp.
#include <signal.h>
#include <time.h>
#include "acequia/hal/guarded_main.hpp"

#include <CLI/CLI.hpp>
#include <csignal>
#include <memory>
#include <optional>
#include <thread>
#include <vector>

#include "acequia/formats/device_profile_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/scenario.hpp"
#include "acequia/formats/sim_setup.hpp"
#include "rig_transports.hpp"

namespace {
volatile std::sig_atomic_t g_signal = 0;
extern "C" void on_signal(int s) {
  g_signal = s;
}
}  // namespace

namespace acequia::rig {
namespace {

using Exit = std::optional<int>;  // set: exit now with this status

int bad(const std::string& m) {
  fmt::print(stderr, "acequia-rig: {}\n", m);
  return 2;
}

int fail(const std::string& m) {
  fmt::print(stderr, "acequia-rig: {}\n", m);
  return 3;
}

void add_options(CLI::App& app, Options& o) {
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
  app.add_option(
         "--plant", o.plant,
         "the canal's physics: linear (the site's Eq. 10 model) or saint-venant (the hydraulic plant); "
         "default: the scenario's, else linear")
      ->check(CLI::IsMember({"linear", "saint-venant"}));
  app.add_option("--hydraulics", o.hydraulics_path,
                 "hydraulics file for --plant saint-venant (default: hydraulics.toml beside the site file)");
  app.add_option("--flow-scale", o.flow_scale,
                 "saint-venant: operating flow as a multiple of the nominal one")
      ->check(CLI::Range(0.3, 2.0));
  app.add_option("--sensor-profile", o.sensor_profile_path,
                 "the level sensors' register map, a device profile file (default: acequia's own)");
  app.add_option("--gate-profile", o.gate_profile_path,
                 "the Modbus gate actuators' register map, a device profile file (default: acequia's own)");
  app.add_option("--trace", o.trace_path, "CSV trace file (written every sensor period)");
  app.add_option("--control", o.control_path, "fault-injection control socket (Unix stream socket path)");
}

Exit parse_command_line(int argc, char** argv, Options& o) {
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
      "3 a transport could not be opened or the plant refused to go on."};
  app.set_version_flag("--version", std::string("acequia-rig ") + ACEQUIA_VERSION_STRING);
  add_options(app, o);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;
  }
  return std::nullopt;
}

// The gate actuators' mode and the options that go with it.
Exit check_gates_mode(Rig& rig) {
  const Options& o = rig.o;
  rig.gates_mode = o.gates == "can"      ? GatesMode::kCan
                   : o.gates == "modbus" ? GatesMode::kModbus
                                         : GatesMode::kNone;
  if (rig.gates_mode == GatesMode::kCan && o.can_if.empty()) return bad("--gates can needs --can-if");
  if (rig.gates_mode != GatesMode::kCan && !o.can_if.empty()) return bad("--can-if needs --gates can");
  if (o.modbus_tcp.empty() && o.modbus_rtu.empty() && rig.gates_mode != GatesMode::kCan)
    return bad("nothing to serve: give --modbus-tcp and/or --modbus-rtu (and --gates)");
  return std::nullopt;
}

// The site, the scenario, the device profiles and the simulated canal (spec: the plant it runs).
Exit load_plant(Rig& rig, formats::PlantSpec& spec, std::string& err) {
  const Options& o = rig.o;
  std::vector<sim_hal::PlantEvent> events;
  sim_hal::SimSettings ss;
  std::string site_path = o.site_path;
  try {
    std::optional<formats::Scenario> sc;
    if (!o.scenario_path.empty()) sc = formats::load_scenario(o.scenario_path);
    if (site_path.empty() && sc) site_path = sc->site_path;
    if (site_path.empty()) return bad("--site is required (or a scenario that names its site)");
    rig.site = formats::load_site(site_path);
    if (sc) {
      formats::check_scenario(*sc, rig.site);
      spec = sc->plant_spec(site_path);
      ss = sc->sim;
      events = sc->plant_events;
    }
  } catch (const std::exception& e) {
    return bad(e.what());
  }
  if (!o.plant.empty()) (void)sim_hal::parse_plant_kind(o.plant, &spec.kind);
  if (!o.hydraulics_path.empty()) spec.hydraulics_path = o.hydraulics_path;
  if (spec.hydraulics_path.empty()) spec.hydraulics_path = formats::default_hydraulics_path(site_path);
  if (o.flow_scale > 0.0) spec.flow_scale = o.flow_scale;
  try {
    if (!o.sensor_profile_path.empty())
      rig.sensor_profile = formats::load_sensor_profile(o.sensor_profile_path);
    if (!o.gate_profile_path.empty()) rig.gate_profile = formats::load_gate_profile(o.gate_profile_path);
  } catch (const std::exception& e) {
    return bad(e.what());
  }
  rig.sim = formats::make_sim_canal(rig.site, spec, ss, events, &err);
  if (!rig.sim) return bad("simulated canal: " + err);
  {
    const double m = o.sensor_period_s / rig.sim->step_s();
    if (std::abs(m - std::round(m)) > 1e-6 || std::round(m) < 1.0)
      return bad(fmt::format("--sensor-period {} s is not a multiple of the plant step {} s",
                             o.sensor_period_s, rig.sim->step_s()));
    rig.steps_per_measure = static_cast<std::int64_t>(std::llround(m));
  }
  return std::nullopt;
}

// The sensors and gates (their ids checked), their registers, the trace file.
Exit build_devices(Rig& rig) {
  const Options& o = rig.o;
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
    rig.sensors.push_back(s);
  }
  for (int g = 0; g < ng; ++g) {
    Gate gt;
    gt.target_m = rig.sim->gate_position_m(g);
    gt.unit = o.gate_unit_base + g + 1;
    gt.node = o.gate_node_base + g + 1;
    rig.gates.push_back(gt);
  }
  rig.size_registers();
  rig.t0_ns = mono_ns();

  if (!o.trace_path.empty()) {
    rig.trace = std::fopen(o.trace_path.c_str(), "w");
    if (rig.trace == nullptr) return bad(fmt::format("--trace {}: {}", o.trace_path, std::strerror(errno)));
    std::string h = "t_s";
    for (int p = 0; p < np; ++p) h += fmt::format(",level_{}_m", p + 1);
    for (int g = 0; g < ng; ++g) h += fmt::format(",gate_{}_m", g + 1);
    std::fprintf(rig.trace, "%s\n", h.c_str());
  }
  return std::nullopt;
}

// The transports the options ask for (closed in reverse order when this goes out of scope).
struct Transports {
  std::unique_ptr<TcpSide> tcp;
  std::unique_ptr<RtuServer> rtu;
  std::unique_ptr<CanSide> can;
  std::unique_ptr<ControlServer> ctl;
};

// Opens them (a bad --modbus-tcp address is a bad option: exit 2).
Exit open_transports(Rig& rig, Transports& t, std::string& err) {
  const Options& o = rig.o;
  if (!o.modbus_tcp.empty()) {
    t.tcp = std::make_unique<TcpSide>();
    if (!t.tcp->open(rig, o.modbus_tcp, &err)) return err.rfind("--", 0) == 0 ? bad(err) : fail(err);
  }
  if (!o.modbus_rtu.empty()) {
    t.rtu = std::make_unique<RtuServer>();
    if (!t.rtu->open(o.modbus_rtu, o.baud, o.parity[0], &err)) return fail(err);
  }
  if (rig.gates_mode == GatesMode::kCan) {
    t.can = std::make_unique<CanSide>();
    if (!t.can->open(o.can_if, rig, &err)) return fail(err);
  }
  if (!o.control_path.empty()) {
    t.ctl = std::make_unique<ControlServer>();
    if (!t.ctl->open(o.control_path, &err)) return fail(err);
  }
  return std::nullopt;
}

void install_signal_handlers() {
  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGTERM, &sa, nullptr);
  sigaction(SIGINT, &sa, nullptr);
  std::signal(SIGPIPE, SIG_IGN);
}

// The devices' first state, then the start-up line (the rig's clock starts here).
void start_plant(Rig& rig, const formats::PlantSpec& spec) {
  const Options& o = rig.o;
  const int np = rig.n_pools(), ng = rig.n_gates();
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
  rig.log("site '{}' ({} pools, {} gates), {} plant{}, time scale {}, sensor period {} s, LOS {} s; {}{}{}{}",
          rig.site.site_name, np, ng, sim_hal::plant_kind_name(spec.kind),
          o.scenario_path.empty() ? "" : ", scenario " + o.scenario_path, o.time_scale, o.sensor_period_s,
          o.los_timeout_s, map, o.modbus_tcp.empty() ? "" : "; Modbus TCP " + o.modbus_tcp,
          o.modbus_rtu.empty() ? "" : fmt::format("; Modbus RTU {} {} 8{}1", o.modbus_rtu, o.baud, o.parity),
          o.control_path.empty() ? "" : "; control " + o.control_path);
}

// One thread per part until --duration, SIGTERM or SIGINT; the exit status.
int serve(Rig& rig, Transports& t) {
  const Options& o = rig.o;
  std::vector<std::thread> th;
  th.emplace_back(plant_thread, std::ref(rig));
  if (t.tcp) th.emplace_back(tcp_thread, std::ref(rig), std::ref(*t.tcp));
  if (t.rtu) th.emplace_back(rtu_thread, std::ref(rig), std::ref(*t.rtu));
  if (t.can) th.emplace_back(can_thread, std::ref(rig), std::ref(*t.can));
  if (t.ctl) th.emplace_back(control_thread, std::ref(rig), std::ref(*t.ctl));
  while (g_signal == 0 && !rig.done.load()) {
    timespec ts{0, 20'000'000};
    nanosleep(&ts, nullptr);
  }
  rig.stop.store(true);
  for (auto& x : th) x.join();
  if (g_signal != 0)
    rig.log("signal {}: stopping", static_cast<int>(g_signal));
  else
    rig.log("--duration {} s reached: stopping", o.duration_s);
  if (rig.trace != nullptr) std::fclose(rig.trace);
  return rig.failed.load() ? 3 : 0;
}

}  // namespace
}  // namespace acequia::rig

static int app_main(int argc, char** argv) {
  using namespace acequia;
  using namespace acequia::rig;
  Options o;
  if (const Exit rc = parse_command_line(argc, argv, o)) return *rc;

  Rig rig;
  rig.o = o;
  if (const Exit rc = check_gates_mode(rig)) return *rc;
  formats::PlantSpec spec;
  std::string err;
  if (const Exit rc = load_plant(rig, spec, err)) return *rc;
  if (const Exit rc = build_devices(rig)) return *rc;
  // transports (exit 3 when one cannot be opened)
  Transports t;
  if (const Exit rc = open_transports(rig, t, err)) return *rc;

  install_signal_handlers();
  start_plant(rig, spec);
  return serve(rig, t);
}

int main(int argc, char** argv) {
  return acequia::guarded_main("acequia-rig", [&] { return app_main(argc, argv); });
}
