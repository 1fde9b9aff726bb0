// Nothing about PAC-UPC is in the code: a five-pool chain described only in TOML is designed,
// written, loaded and run, and a chain beyond the compile-time capacity is refused.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>

#include "acequia/formats/design_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/offline/design.hpp"
#include "acequia/sim/runner.hpp"

using namespace acequia;
namespace fs = std::filesystem;

namespace {
std::string dir() {
  static const std::string d = [] {
    auto p = fs::temp_directory_path() / ("acequia_chain_" + std::to_string(::getpid()));
    fs::create_directories(p);
    return p.string();
  }();
  return d;
}
std::string chain_site(int n) {
  std::string t = "[site]\nname = \"chain\"\n";
  for (int g = 1; g <= n; ++g)
    t += "[[gates]]\nopening_op_m = 0.4\nmin_opening_m = 0.1\nmax_opening_m = 0.7\nmax_rate_m_s = 0.002\n";
  for (int p = 1; p <= n; ++p) {
    t += "[[pools]]\nlevel_op_m = 1.0\nsensor_min_m = 0.0\nsensor_max_m = 2.0\nelements = [\n";
    if (p < n) {
      t += "  { gate = " + std::to_string(p) +
           ", b0 = 0.4, b1 = 0.004, tau_s = " + std::to_string(15 + 5 * p) + ".0 },\n";
      t += "  { gate = " + std::to_string(p + 1) + ", b0 = -0.3, b1 = -0.003, tau_s = 5.0 },\n";
    } else {
      t += "  { gate = " + std::to_string(p) + ", b1 = 0.002, a = 0.004, tau_s = 30.0 },\n";
    }
    t += "]\n";
  }
  return t;
}
std::string per(int n, const std::string& v) {
  std::string s = "[";
  for (int i = 0; i < n; ++i) s += (i ? ", " : "") + v;
  return s + "]";
}
std::string chain_controller(int n) {
  std::string t = "[design]\nname = \"chain\"\nts_s = 10.0\nsensor_period_s = 1.0\n[gpc]\n";
  t += "horizon = " + per(n, "20") + "\ncontrol_horizon = " + per(n, "10") + "\ndelta = " + per(n, "1111.0") +
       "\nlambda = " + per(n, "4444.0") + "\n[observer]\npoles_rad_s = " + per(n, "[-0.8, -0.8, -0.8]") +
       "\n[pi]\ngate = [";
  for (int i = 1; i <= n; ++i) t += (i > 1 ? ", " : "") + std::to_string(i);
  t += "]\nitse_step_m = " + per(n, "0.05") + "\nsim_step_s = 1.0\n";
  return t;
}
void write(const std::string& p, const std::string& t) {
  std::ofstream(p) << t;
}
}  // namespace

TEST(Chain, FivePoolsFromTomlOnly) {
  const int n = 5;
  write(dir() + "/site.toml", chain_site(n));
  write(dir() + "/controller.toml", chain_controller(n));
  write(dir() + "/step.toml",
        "[scenario]\nname = \"C3\"\nduration_s = 3600\nsite = \"site.toml\"\n"
        "[[events]]\nt_s = 60.0\nkind = \"setpoint_step\"\npool = 3\nvalue = 0.05\n");
  const auto site = formats::load_site(dir() + "/site.toml");
  ASSERT_EQ(site.n_pools, 5);
  const auto settings = formats::load_design_settings(dir() + "/controller.toml", site);
  control::DesignReport rep;
  std::string err;
  auto gains = control::design(site, settings, &rep, &err);
  ASSERT_TRUE(gains) << err;
  EXPECT_LT(rep.spectral_radius, 1.0);
  gains->model_hash = formats::model_hash(site);
  formats::write_gains(dir() + "/gains.toml", *gains);
  const auto loaded = formats::load_gains(dir() + "/gains.toml", site);
  EXPECT_EQ(loaded->n_rows, 5 * 20);
  const auto sc = formats::load_scenario(dir() + "/step.toml");
  for (auto law : {control::Law::kGpcGpi, control::Law::kPi}) {
    const auto r = sim::run_scenario(site, *loaded, sc, law, false);
    EXPECT_LT(r.metrics[2].settling_2pct_s, 1800.0) << control::law_name(law);
    for (int p = 0; p < n; ++p)
      EXPECT_LT(r.final_abs_dev_m[static_cast<std::size_t>(p)], 0.001) << "pool " << p + 1;
  }
}

TEST(Chain, BeyondCapacityRefused) {
  write(dir() + "/site9.toml", chain_site(control::kMaxPools + 1));
  try {
    formats::load_site(dir() + "/site9.toml");
    ADD_FAILURE() << "a 9-pool site was accepted";
  } catch (const formats::ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("gates must list 1..8 gates, got 9"), std::string::npos) << e.what();
  }
}
