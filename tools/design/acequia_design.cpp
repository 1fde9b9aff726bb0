// acequia-design: offline design of the GPC + GPI controller and the PI baseline for a site,
// written as a gains file the firmware loads (static matrices, full precision, provenance, checksum).
#include <fmt/format.h>
#include <CLI/CLI.hpp>
#include "acequia/hal/guarded_main.hpp"

#include <cstdio>

#include "acequia/formats/design_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/params.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/offline/design.hpp"

using namespace acequia;

namespace {

// The design report, part by part, as acequia-design prints it.
void print_gpc(const control::PlantModel& site, const control::Gains* gains, const control::DesignReport& rep) {
  fmt::print("  GPC: {} prediction rows, {} states\n", gains->n_rows, gains->n_states);
  for (int p = 0; p < site.n_pools; ++p) {
    const auto i = static_cast<std::size_t>(p);
    fmt::print("    pool {}: window j = {}..{}, delta = {}{}{}\n", p + 1, gains->n1[i],
               gains->n1[i] + gains->horizon[i] - 1, gains->delta[i],
               gains->reference_tau_s[i] > 0.0
                   ? fmt::format(", reference trajectory tau = {} s", gains->reference_tau_s[i])
                   : std::string(),
               gains->disturbance_tau_s[i] > 0.0
                   ? fmt::format(", plain GPC disturbance tau = {} s (T filter {} s)",
                                 gains->disturbance_tau_s[i], gains->disturbance_filter_tau_s[i])
                   : std::string());
  }
  for (int g = 0; g < site.n_gates; ++g) {
    const auto i = static_cast<std::size_t>(g);
    fmt::print("    gate {}: control horizon {}, lambda = {}\n", g + 1, gains->control_horizon[i],
               gains->lambda[i]);
  }
  fmt::print("  nominal closed-loop spectral radius (unconstrained): {:.6f}\n", rep.spectral_radius);
  fmt::print("  first gate moves [mm] for a +1 cm setpoint step:\n        ");
  for (int p = 0; p < site.n_pools; ++p) fmt::print("   pool {}", p + 1);
  fmt::print("\n");
  for (int g = 0; g < site.n_gates; ++g) {
    fmt::print("    gate {}", g + 1);
    for (int p = 0; p < site.n_pools; ++p)
      fmt::print(" {:8.3f}", 1000.0 * 0.01 * rep.unit_step_moves(g, p));
    fmt::print("\n");
  }
}

void print_observers_and_pi(const control::PlantModel& site, const control::DesignSettings& s,
                            const control::Gains* gains, const control::DesignReport& rep) {
  fmt::print("  GPI observers (discretised at {} s):\n", s.sensor_period_s);
  for (int p = 0; p < site.n_pools; ++p) {
    const auto i = static_cast<std::size_t>(p);
    const auto& l = rep.obs_lambda[i];
    fmt::print(
        "    pool {}: poles {} {} {} rad/s -> lambda2 = {:.4g}, lambda1 = {:.4g}, lambda0 = {:.4g}; "
        "L = [{:.5g}, {:.5g}, {:.5g}]\n",
        p + 1, s.obs_poles[i][0], s.obs_poles[i][1], s.obs_poles[i][2], l[0], l[1], l[2],
        gains->obs_l[i](0), gains->obs_l[i](1), gains->obs_l[i](2));
  }
  fmt::print("  PI baseline (ITSE-optimal with the gate limits, {} s simulation step, {}):\n",
             s.pi_sim_step_s,
             s.pi_sequential ? "sequential: each pool's PI on the whole canal with the upstream PIs closed"
                             : "decentralised: each PI on its own loop");
  for (int p = 0; p < site.n_pools; ++p) {
    const auto& pi = rep.pi[static_cast<std::size_t>(p)];
    fmt::print(
        "    pool {} on gate {}: Kp = {:.5g}, Ti = {:.5g} s, ITSE = {:.6g} m^2 s^2 "
        "(step {} m, horizon {:.0f} h, {} evaluations)\n",
        p + 1, s.pi_gate[static_cast<std::size_t>(p)] + 1, pi.kp, pi.ti_s, pi.itse,
        s.pi_step_m[static_cast<std::size_t>(p)], pi.horizon_s / 3600.0, pi.evaluations);
  }
}

}  // namespace

static int app_main(int argc, char** argv) {
  CLI::App app{
      "acequia-design: precompute the controller for a canal site.\n"
      "Reads the site (pools, gate/level transfer functions, limits) and the controller settings\n"
      "(Ts, horizons, weights, observer poles, PI tuning step), designs the MIMO GPC first-move gains\n"
      "and free-response matrix, the GPI observers at the sensor rate and ITSE-optimal PI gains with\n"
      "the gate limits in force, prints a design report and writes the gains file.\n\n"
      "Example:\n"
      "  acequia-design --site deploy/sites/pac-upc/site.toml \\\n"
      "                 --controller deploy/sites/pac-upc/controller.toml \\\n"
      "                 --out deploy/sites/pac-upc/gains.toml\n\n"
      "--config-reference prints the controller settings file's keys (Markdown, as in docs/CONFIG.md).\n\n"
      "Exit status: 0 design written, 1 design unstable (written only with --force), 2 bad input."};
  app.set_version_flag("--version", std::string("acequia-design ") + ACEQUIA_VERSION_STRING);
  std::string site_path, ctl_path, out_path;
  bool force = false;
  app.add_option("--site", site_path, "site file (TOML)")->required();
  app.add_option("--controller", ctl_path, "controller design settings (TOML)")->required();
  app.add_option("--out", out_path, "gains file to write")->required();
  app.add_flag("--force", force, "write the gains even if the nominal closed loop is unstable");
  app.add_flag_callback(
      "--config-reference",
      [] {
        fmt::print("{}", formats::params_markdown("", "", formats::design_settings_reference()));
        throw CLI::Success();
      },
      "print the controller design file's reference (Markdown, docs/CONFIG.md) and exit");
  CLI11_PARSE(app, argc, argv);

  try {
    const control::PlantModel site = formats::load_site(site_path);
    const control::DesignSettings s = formats::load_design_settings(ctl_path, site);
    std::string err;
    control::DesignReport rep;
    fmt::print("acequia-design {}: site '{}' ({} pools, {} gates), design '{}'\n", ACEQUIA_VERSION_STRING,
               site.site_name, site.n_pools, site.n_gates, s.name);
    fmt::print("  Ts = {} s, sensor period = {} s, estimate low-pass {} s\n", s.ts_s, s.sensor_period_s,
               s.estimate_lpf_tau_s);
    auto gains = control::design(site, s, &rep, &err);
    if (!gains) {
      fmt::print(stderr, "acequia-design: {}: {}\n", ctl_path, err);
      return 2;
    }
    gains->tool_version = fmt::format("acequia-design {}", ACEQUIA_VERSION_STRING);
    gains->model_hash = formats::model_hash(site);
    fmt::print("  model hash {}\n", gains->model_hash);
    print_gpc(site, gains.get(), rep);
    print_observers_and_pi(site, s, gains.get(), rep);
    for (const auto& w : rep.warnings) fmt::print("  WARNING: {}\n", w);
    const bool unstable = rep.spectral_radius >= 1.0;
    if (unstable && !force) {
      fmt::print(stderr,
                 "acequia-design: the design is unstable; not writing {} (use --force to write anyway)\n",
                 out_path);
      return 1;
    }
    formats::write_gains(out_path, *gains);
    fmt::print("  wrote {}\n", out_path);
    return unstable ? 1 : 0;
  } catch (const formats::ConfigError& e) {
    fmt::print(stderr, "acequia-design: {}\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    fmt::print(stderr, "acequia-design: {}\n", e.what());
    return 2;
  }
}

int main(int argc, char** argv) {
  return acequia::guarded_main("acequia-design", [&] { return app_main(argc, argv); });
}
