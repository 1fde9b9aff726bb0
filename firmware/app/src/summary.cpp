#include <fmt/format.h>

#include <string>

#include "acequia/app/application.hpp"
#include "acequia/control/closed_loop.hpp"
#include "acequia/control/index.hpp"

namespace acequia::app {
using acequia::us;

void print_summary(const runtime::Loaded& L, runtime::HalBackends backends) {
  const auto& c = L.cfg;
  fmt::print("config {}: valid\n", c.path);
  fmt::print("  site {} ({}): {} pools, {} gates\n", L.site.site_name, c.site_path, L.site.n_pools,
             L.site.n_gates);
  fmt::print("  gains {}: design '{}', {}, Ts = {} s, sensor period {} s, {} rows\n", c.gains_path,
             L.gains->design_name, L.gains->model_hash.substr(0, 19), L.gains->ts_s, L.gains->sensor_period_s,
             L.gains->n_rows);
  // The loader refused the gains unless every law stabilises the site's nominal model; the figures.
  control::ClosedLoopRadii cl;
  std::string why;
  if (control::closed_loop_radii(L.site, *L.gains, &cl, &why))
    fmt::print(
        "  nominal closed-loop spectral radius on the site's model (per control period, < 1: stable): GPC "
        "{:.6f}, GPC+GPI {:.6f} (observers {:.6f}), PI {:.6f}\n",
        cl.gpc, cl.gpc_gpi, cl.observers, cl.pi);
  std::string ref;
  for (int p = 0; p < L.site.n_pools; ++p)
    if (L.gains->reference_tau_s[us(p)] > 0.0)
      ref += fmt::format("{}pool {} {} s", ref.empty() ? "" : ", ", p + 1, L.gains->reference_tau_s[us(p)]);
  if (!ref.empty()) fmt::print("  GPC reference trajectory (a new setpoint approached along it): {}\n", ref);
  std::string dist;
  for (int p = 0; p < L.site.n_pools; ++p)
    if (L.gains->disturbance_tau_s[us(p)] > 0.0)
      dist += fmt::format("{}pool {} {} s (T filter {} s)", dist.empty() ? "" : ", ", p + 1,
                          L.gains->disturbance_tau_s[us(p)], L.gains->disturbance_filter_tau_s[us(p)]);
  if (!dist.empty())
    fmt::print("  plain GPC disturbance model (the residual's change continued, decaying): {}\n", dist);
  fmt::print("  hal {} (time scale {}){}{}\n", runtime::hal_kind_name(c.hal_kind), c.time_scale,
             c.loop.monitor_only ? ", MONITOR ONLY" : "",
             c.sim_scenario.empty() ? "" : fmt::format(", scenario {}", c.sim_scenario));
  if (const auto* b = runtime::find_backend(backends, c.hal_kind)) {
    for (const auto& l : b->describe(L)) fmt::print("  {}\n", l);
    for (const auto& w : b->warnings(L)) fmt::print("  WARNING: {}\n", w);
  }
  fmt::print("  loop: AUTO runs {}, initial mode {}, {} overruns in a row raise a fault\n",
             control::law_name(c.loop.auto_law), loop::mode_name(c.loop.initial_mode),
             c.loop.supervision.max_consecutive_overruns);
  for (int g = 0; g < L.site.n_gates; ++g) {
    const auto& gs = c.loop.supervision.gates[us(g)];
    fmt::print("  gate {} fault action: {}\n", g + 1,
               gs.action == loop::FaultAction::kHoldStop
                   ? std::string("hold position, stop motor")
                   : fmt::format("go to {:.3f} m at the rate limit", gs.preset_opening_m));
  }
  fmt::print("  real time: priority {}, memory lock {}, cpu {}\n", c.rt_priority,
             c.lock_memory ? "on" : "off", c.cpu);
  fmt::print("  state {}, logs {}, socket {}\n", c.state_dir, c.log_dir, c.socket_path);
  const auto& sc = c.scada;
  std::string allow;
  for (const auto& a : sc.allowlist) allow += (allow.empty() ? "" : ", ") + a;
  if (!sc.enabled)
    fmt::print("  scada: off\n");
  else
    fmt::print("  scada: Modbus TCP on {}:{}{} unit {}, up to {} clients, writes {}\n", sc.bind, sc.port,
               sc.bind == "0.0.0.0" ? " (EVERY interface)" : "", sc.unit_id, sc.max_clients,
               !sc.writes_enabled ? std::string("refused (writes_enabled = false)")
               : allow.empty()    ? std::string("refused (empty allowlist)")
                                  : "allowed to " + allow);
}

}  // namespace acequia::app
