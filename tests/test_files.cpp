// Site, controller, scenario and gains files: good ones load, every kind of bad one is refused with
// a message that names the file and the key.
#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <regex>

#include "acequia/formats/design_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/site.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/control/closed_loop.hpp"
#include "acequia/control/controller.hpp"
#include "acequia/formats/scenario.hpp"
#include "test_util.hpp"

using namespace acequia;
namespace fs = std::filesystem;

namespace {
std::string tmp_dir() {
  static const std::string d = [] {
    auto p = fs::temp_directory_path() / ("acequia_test_files_" + std::to_string(::getpid()));
    fs::create_directories(p);
    return p.string();
  }();
  return d;
}
std::string write_tmp(const std::string& name, const std::string& text) {
  std::string p = tmp_dir() + "/" + name;
  std::ofstream(p) << text;
  return p;
}
std::string slurp(const std::string& p) {
  return formats::read_file(p);
}
std::string replace_once(std::string s, const std::string& from, const std::string& to) {
  const auto pos = s.find(from);
  EXPECT_NE(pos, std::string::npos) << "test setup: '" << from << "' not found";
  if (pos != std::string::npos) s.replace(pos, from.size(), to);
  return s;
}
// Expects ConfigError whose message contains every fragment.
template <typename F>
void expect_refused(F f, std::initializer_list<std::string> fragments) {
  try {
    f();
    ADD_FAILURE() << "accepted, expected a refusal mentioning " << *fragments.begin();
  } catch (const formats::ConfigError& e) {
    const std::string m = e.what();
    for (const auto& frag : fragments) EXPECT_NE(m.find(frag), std::string::npos) << "message: " << m;
  }
}
// Rewrites the checksum so that a deliberately edited gains file passes the checksum stage.
std::string reseal(const std::string& text) {
  const auto pos = text.rfind("\n[checksum]\n");
  const std::string body = text.substr(0, pos + 1);
  return body + "[checksum]\nsha256 = \"" + formats::sha256_hex(body) + "\"\n";
}
}  // namespace

// A second element of a gate on a pool with another pole: a second time scale, taken.
TEST(Site, AGateListedTwiceWithTwoPolesLoads) {
  const std::string text =
      replace_once(slurp(test::site_path()), "{ gate = 2, b0 = -0.5, b1 = -0.0055, a = 0.0, tau_s = 4.0 },",
                   "{ gate = 2, b0 = -0.5, b1 = -0.0055, a = 0.0, tau_s = 4.0 },\n"
                   "  { gate = 2, b1 = -0.0001, a = 0.002, tau_s = 40.0 },");
  const auto m = formats::load_site(write_tmp("site_gate_twice.toml", text));
  ASSERT_EQ(m.pools[0].n_elements, 3);
  EXPECT_EQ(m.pools[0].elements[2].gate, 1);
  EXPECT_EQ(m.pools[0].elements[2].a, 0.002);
}

TEST(Site, ShippedSiteLoads) {
  const auto m = formats::load_site(test::site_path());
  EXPECT_EQ(m.n_pools, 3);
  EXPECT_EQ(m.n_gates, 3);
  EXPECT_EQ(m.pools[1].elements[0].tau_s, 45.0);
  for (int g = 0; g < 3; ++g) {
    const auto& gt = m.gates[static_cast<std::size_t>(g)];
    EXPECT_DOUBLE_EQ(gt.max_rate_m_s, 0.0015);  // 1.5 cm per 10 s
    EXPECT_NEAR(gt.max_opening_m - gt.opening_op_m, 0.25, 1e-12);
    EXPECT_NEAR(gt.opening_op_m - gt.min_opening_m, 0.25, 1e-12);
  }
}

// Issue 20, item 12: every pool has an operating band that bounds its setpoints; by default the
// sensor range less 10 % of its span at each end (PAC-UPC: 0..1.5 m -> [0.15, 1.35] m; at most half
// the room between the operating level and that end), or the
// site's own level_min_m / level_max_m. The band is not dynamics: it leaves the model hash alone, so
// the gains designed for the site keep loading.
TEST(Site, EveryPoolHasAnOperatingBandOutsideTheModelHash) {
  const auto m = formats::load_site(test::site_path());
  for (int p = 0; p < 3; ++p) {
    const auto& pl = m.pools[static_cast<std::size_t>(p)];
    EXPECT_NEAR(pl.band_min_m(), 0.15, 1e-12);
    EXPECT_NEAR(pl.band_max_m(), 1.35, 1e-12);
  }
  const std::string text = replace_once(slurp(test::site_path()), "sensor_max_m = 1.5\n",
                                        "sensor_max_m = 1.5\nlevel_min_m = 0.6\nlevel_max_m = 1.0\n");
  const auto b = formats::load_site(write_tmp("site_band.toml", text));
  EXPECT_EQ(b.pools[0].band_min_m(), 0.6);
  EXPECT_EQ(b.pools[0].band_max_m(), 1.0);
  EXPECT_NEAR(b.pools[1].band_min_m(), 0.15, 1e-12);  // the others keep the default
  EXPECT_EQ(formats::model_hash(b), formats::model_hash(m));
  EXPECT_NO_THROW(formats::parse_gains("gains.toml", slurp(test::site_file("gains.toml")), b));
  // A sensor far wider than the canal (0..10 m, the pool run at 0.8 m): the default margin is at most
  // half the room between the operating level and the range's end, so the band still holds it.
  const std::string wide =
      replace_once(slurp(test::site_path()), "sensor_max_m = 1.5\n", "sensor_max_m = 10\n");
  const auto w = formats::load_site(write_tmp("site_wide.toml", wide));
  EXPECT_DOUBLE_EQ(w.pools[0].band_min_m(), 0.4);
  EXPECT_DOUBLE_EQ(w.pools[0].band_max_m(), 9.0);
}

struct BadSite {
  const char* what;
  const char* from;
  const char* to;
  std::vector<std::string> expect;
};
// How gtest names a case in its output (instead of the struct's bytes).
void PrintTo(const BadSite& b, std::ostream* os) {
  *os << b.what;
}

class SiteErrors : public ::testing::TestWithParam<BadSite> {};
TEST_P(SiteErrors, RefusedNamingTheKey) {
  const BadSite& b = GetParam();
  const std::string text = replace_once(slurp(test::site_path()), b.from, b.to);
  const std::string p = write_tmp(std::string("site_") + b.what + ".toml", text);
  try {
    formats::load_site(p);
    ADD_FAILURE() << b.what << ": accepted";
  } catch (const formats::ConfigError& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find(p), std::string::npos) << m;
    for (const auto& f : b.expect) EXPECT_NE(m.find(f), std::string::npos) << b.what << ": " << m;
  }
}
INSTANTIATE_TEST_SUITE_P(
    Kinds, SiteErrors,
    ::testing::Values(
        BadSite{"unknown_key",
                "max_rate_m_s = 0.0015\n",
                "max_rate_m_s = 0.0015\nspeed = 3\n",
                {"gates[0].speed", "not a known key"}},
        BadSite{"wrong_type",
                "opening_op_m = 0.30",
                "opening_op_m = \"open\"",
                {"gates[0].opening_op_m", "must be a number"}},
        BadSite{"negative_rate",
                "max_rate_m_s = 0.0015",
                "max_rate_m_s = -1",
                {"gates[0].max_rate_m_s", "must be > 0 m/s, got -1"}},
        BadSite{"negative_delay",
                "tau_s = 45.0",
                "tau_s = -45.0",
                {"pools[1].elements[0].tau_s", "must be in [0, 3600] s, got -45"}},
        BadSite{"bad_gate_ref",
                "{ gate = 3, b0 = -0.4",
                "{ gate = 7, b0 = -0.4",
                {"pools[1].elements[1].gate", "1..3, got 7"}},
        BadSite{"missing_key", "level_op_m = 0.80\n", "\n", {"pools[0].level_op_m", "is missing"}},
        BadSite{"op_outside_range",
                "min_opening_m = 0.05",
                "min_opening_m = 0.35",
                {"gates[0].opening_op_m", "must lie within"}},
        BadSite{"syntax", "[site]", "[site", {"TOML syntax error"}},
        BadSite{"band_below_the_sensor",
                "sensor_max_m = 1.5\n",
                "sensor_max_m = 1.5\nlevel_min_m = 0.0\n",
                {"pools[0].level_min_m", "must lie inside the sensor range (0, 1.5), got 0"}},
        BadSite{"band_above_the_sensor",
                "sensor_max_m = 1.5\n",
                "sensor_max_m = 1.5\nlevel_max_m = 1.5\n",
                {"pools[0].level_max_m", "must lie in (level_min_m = 0.15, sensor_max_m = 1.5), got 1.5"}},
        BadSite{"band_upside_down",
                "sensor_max_m = 1.5\n",
                "sensor_max_m = 1.5\nlevel_min_m = 1.0\nlevel_max_m = 0.9\n",
                {"pools[0].level_max_m", "must lie in (level_min_m = 1, "}},
        BadSite{"op_outside_the_band",
                "sensor_max_m = 1.5\n",
                "sensor_max_m = 1.5\nlevel_min_m = 0.9\n",
                {"pools[0].level_op_m",
                 "must lie in the operating band [level_min_m = 0.9, level_max_m = 1.35]"}},
        BadSite{"band_not_a_number",
                "sensor_max_m = 1.5\n",
                "sensor_max_m = 1.5\nlevel_max_m = 1e300\n",
                {"pools[0].level_max_m", "got 1e+300"}},
        BadSite{"nan", "b1 = 0.0035", "b1 = nan", {"pools[0].elements[0].b1", "finite"}},
        BadSite{"feedthrough_no_delay",
                "b1 = -0.0055, a = 0.0, tau_s = 4.0",
                "b1 = -0.0055, a = 0.0, tau_s = 0.0",
                {"pools[0].elements[1].b0", "needs a dead time"}},
        // A gate may act on a pool twice (two time scales), but not with one pole, and
        // not three times.
        BadSite{"gate_twice_same_pole",
                "{ gate = 2, b0 = -0.5, b1 = -0.0055, a = 0.0, tau_s = 4.0 },",
                "{ gate = 2, b0 = -0.5, b1 = -0.0055, a = 0.0, tau_s = 4.0 },\n"
                "  { gate = 2, b1 = -0.001, a = 0.0, tau_s = 40.0 },",
                {"pools[0].elements[2].a", "gate 2 is already listed for this pool with the same pole"}},
        BadSite{"gate_three_times",
                "{ gate = 2, b0 = -0.5, b1 = -0.0055, a = 0.0, tau_s = 4.0 },",
                "{ gate = 2, b0 = -0.5, b1 = -0.0055, a = 0.0, tau_s = 4.0 },\n"
                "  { gate = 2, b1 = -0.001, a = 0.01, tau_s = 40.0 },\n"
                "  { gate = 2, b1 = -0.001, a = 0.001, tau_s = 40.0 },",
                {"pools[0].elements[3].gate", "gate 2 is already listed twice for this pool"}}),
    [](const auto& i) { return std::string(i.param.what); });

TEST(Controller, BadSettingsRefused) {
  const auto site = formats::load_site(test::site_path());
  const std::string base = slurp(test::site_file("controller.toml"));
  struct Case {
    const char* from;
    const char* to;
    std::vector<std::string> expect;
  };
  const std::vector<Case> cases = {
      {"horizon = [15, 15, 40]", "horizon = [15, 15]", {"gpc.horizon", "must have 3 entries"}},
      {"lambda = [2000.0, 800.0, 3000.0]",
       "lambda = [2000.0, 0.0, 3000.0]",
       {"gpc.lambda[1]", "must be in (0, 1000000000], got 0"}},
      {"horizon = [15, 15, 40]", "horizon = [15, 15, 400]", {"gpc.horizon[2]", "1..64"}},
      {"horizon = [15, 15, 40]", "horizon = [15.0, 15, 40]", {"gpc.horizon[0]", "must be an integer"}},
      {"sensor_period_s = 1.0", "sensor_period_s = 3.0", {"design.sensor_period_s", "divide"}},
      {"[-1.0, -1.0, -1.0]", "[-1.0, 1.0, -1.0]", {"observer.poles_rad_s[2][1]", "stable"}},
      {"gate = [1, 2, 3]", "gate = [1, 2, 4]", {"pi.gate[2]", "gate number 1..3"}},
      {"[pi]", "[pid]", {"pid", "not a known key"}},
      {"gate = [1, 2, 3]",
       "gate = [1, 2, 3]\ntuning = \"joint\"",
       {"pi.tuning", "decentralised or sequential"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\nreference_tau_s = [60.0, -1.0, 60.0]",
       {"gpc.reference_tau_s[1]", "must be in [0, 86400] s, got -1"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\nreference_tau_s = [60.0, 1e9, 60.0]",
       {"gpc.reference_tau_s[1]", "must be in [0, 86400] s, got 1000000000"}},
      {"lambda = [2000.0, 800.0, 3000.0]",
       "lambda = [2000.0, 1e300, 3000.0]",
       {"gpc.lambda[1]", "must be in (0, 1000000000], got 1e+300"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\nreference_tau_s = [60.0]",
       {"gpc.reference_tau_s", "must have 3 entries"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\ndisturbance_tau_s = [180.0, -1.0, 180.0]",
       {"gpc.disturbance_tau_s[1]", "must be in [0, 86400] s, got -1"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\ndisturbance_tau_s = [180.0, 0.0, 180.0]\ndisturbance_filter_tau_s = [20.0, "
       "20.0, 20.0]",
       {"gpc.disturbance_filter_tau_s[1]", "needs disturbance_tau_s > 0"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\ndisturbance_tau_s = [180.0, 180.0, 180.0]\ndisturbance_filter_tau_s = [20.0, "
       "20.0, 180.0]",
       {"gpc.disturbance_filter_tau_s[2]", "must be below disturbance_tau_s"}},
      {"horizon = [15, 15, 40]",
       "horizon = [15, 15, 40]\ndisturbance_tau_s = [180.0, 180.0]",
       {"gpc.disturbance_tau_s", "must have 3 entries"}},
  };
  int i = 0;
  for (const auto& c : cases) {
    const std::string p = write_tmp("ctl_" + std::to_string(i++) + ".toml", replace_once(base, c.from, c.to));
    expect_refused([&] { formats::load_design_settings(p, site); }, {c.expect[0], c.expect[1], p});
  }
}

TEST(Scenario, ShippedScenariosLoadAndFitTheSite) {
  const auto site = formats::load_site(test::site_path());
  int n = 0;
  for (const auto& e : fs::directory_iterator(test::site_file("scenarios"))) {
    const auto sc = formats::load_scenario(e.path().string());
    EXPECT_NO_THROW(formats::check_scenario(sc, site)) << e.path();
    EXPECT_FALSE(sc.site_path.empty());
    ++n;
  }
  EXPECT_GE(n, 8);
}

TEST(Scenario, BadScenariosRefused) {
  const auto site = formats::load_site(test::site_path());
  const std::string base = slurp(test::site_file("scenarios/s1_pool1_step.toml"));
  const std::string p1 = write_tmp("sc_kind.toml", replace_once(base, "setpoint_step", "flood"));
  expect_refused([&] { formats::load_scenario(p1); }, {"events[0].kind", "unknown event kind 'flood'"});
  const std::string p2 = write_tmp("sc_time.toml", replace_once(base, "t_s = 60.0", "t_s = 99999.0"));
  expect_refused([&] { formats::load_scenario(p2); }, {"events[0].t_s", "must be within"});
  // A pool number the format allows but the site does not have: refused against the site.
  const std::string p3 = write_tmp("sc_pool.toml", replace_once(base, "pool = 1", "pool = 4"));
  const auto sc = formats::load_scenario(p3);
  expect_refused([&] { formats::check_scenario(sc, site); }, {"pool 4 does not exist"});
  // Beyond any canal acequia supports: refused when the file is read.
  const std::string p3b = write_tmp("sc_pool9.toml", replace_once(base, "pool = 1", "pool = 9"));
  expect_refused([&] { formats::load_scenario(p3b); }, {"events[0].pool", "1..8", "got 9"});
  const std::string p4 = write_tmp("sc_dur.toml", replace_once(base, "duration_s = 1800", "duration_s = -5"));
  expect_refused([&] { formats::load_scenario(p4); }, {"scenario.duration_s"});
}

// Issue 20, items 8 and 12: every value of a scenario is bounded by what the canal can do, and the
// refusal names the file and the key -- a setpoint step to a setpoint outside the pool's operating
// band (1e300 used to be silently not applied, with inf metrics), sensor noise beyond what a site may
// declare (1e300 used to be refused as "level sensor gives no usable value", naming no key), offtakes
// that move a level faster than 0.1 m/s, spikes beyond the sensor range, fault and hang values, and
// model mismatches beyond 0.1..10.
TEST(Scenario, ValuesBeyondWhatTheCanalCanDoAreRefusedNamingTheKey) {
  const auto site = formats::load_site(test::site_path());
  const std::string s1 = slurp(test::site_file("scenarios/s1_pool1_step.toml"));
  const std::string s4 = slurp(test::site_file("scenarios/s4_pool2_offtake.toml"));
  struct Case {
    std::string base, from, to;
    std::vector<std::string> expect;
  };
  const std::vector<Case> cases = {
      {s1, "value = 0.10", "value = 1e300", {"events[0].value", "must be in [-0.65, 0.55] m", "got 1e+300"}},
      {s1, "value = 0.10", "value = 0.6", {"events[0].value", "operating band [0.15, 1.35] m"}},
      {s1, "value = 0.10", "value = -0.8", {"events[0].value", "got -0.8"}},
      {s1, "[[events]]", "[sensors]\nnoise_std_m = 1e300\n[[events]]", {"sensors.noise_std_m", "got 1e+300"}},
      {s1, "[[events]]", "[sensors]\nnoise_std_m = 0.2\n[[events]]", {"sensors.noise_std_m", "[0, 0.075] m"}},
      {s1, "[[events]]", "[sensors]\nquantum_m = 0.5\n[[events]]", {"sensors.quantum_m", "[0, 0.075] m"}},
      {s1, "[[events]]", "[plant]\ngain_scale = 1e-300\n[[events]]", {"plant.gain_scale", "[0.1, 10]"}},
      {s1, "[[events]]", "[plant]\ndelay_scale = 1e300\n[[events]]", {"plant.delay_scale", "[0.1, 10]"}},
      {s4, "value = 0.1", "value = 1e300", {"events[0].value", "within +-62.5", "0.1 m/s"}},
      {s1,
       "kind = \"setpoint_step\"\npool = 1\nvalue = 0.10",
       "kind = \"sensor_spike\"\npool = 1\nvalue = 9.0",
       {"events[0].value", "within +-1.5 m"}},
      {s1,
       "kind = \"setpoint_step\"\npool = 1\nvalue = 0.10",
       "kind = \"gate_fault\"\ngate = 1\nvalue = 2",
       {"events[0].value", "must be 0"}},
      {s1,
       "kind = \"setpoint_step\"\npool = 1\nvalue = 0.10",
       "kind = \"hal_hang\"\npool = 1\nvalue = 1e9",
       {"events[0].value", "[0, 60] s"}},
      {s1,
       "kind = \"setpoint_step\"\npool = 1\nvalue = 0.10",
       "kind = \"gate_drift\"\ngate = 1\nvalue = 5",
       {"events[0].value", "+-0.1 m/s"}},
      {s1,
       "kind = \"setpoint_step\"\npool = 1\nvalue = 0.10",
       "kind = \"sensor_nan\"\npool = 1\nvalue = 3",
       {"events[0].value", "is not used by sensor_nan"}},
      {s1,
       "kind = \"setpoint_step\"\npool = 1\nvalue = 0.10",
       "kind = \"gate_opening\"\ngate = 1\nvalue = 1e300",
       {"events[0].value", "outside gate 1's travel"}},
  };
  int i = 0;
  for (const auto& c : cases) {
    const std::string p =
        write_tmp("sc_bound_" + std::to_string(i++) + ".toml", replace_once(c.base, c.from, c.to));
    try {
      formats::check_scenario(formats::load_scenario(p), site);
      ADD_FAILURE() << "accepted: " << c.to;
    } catch (const formats::ConfigError& e) {
      const std::string m = e.what();
      EXPECT_NE(m.find(p), std::string::npos) << m;
      for (const auto& f : c.expect) EXPECT_NE(m.find(f), std::string::npos) << c.to << ": " << m;
    }
  }
}

// ---- gains file ----

class GainsFile : public ::testing::Test {
 protected:
  void SetUp() override {
    site = formats::load_site(test::site_path());
    path = test::site_file("gains.toml");
    text = slurp(path);
  }
  // The shipped file with `keys` (whole lines) added to [gpc] after its lambda line, resealed.
  std::string with_gpc_keys(const std::string& keys) const {
    const std::string lam = text.substr(text.find("\nlambda = ") + 1);
    const std::string lam_line = lam.substr(0, lam.find('\n') + 1);
    return reseal(replace_once(text, lam_line, lam_line + keys));
  }
  control::PlantModel site;
  std::string path, text;
};

TEST_F(GainsFile, ShippedGainsLoadAndRoundTripExactly) {
  auto g = formats::load_gains(path, site, 10.0);
  EXPECT_EQ(g->n_pools, 3);
  EXPECT_EQ(g->n_rows, 70);
  EXPECT_EQ(g->model_hash, formats::model_hash(site));
  // Writing what was read reproduces the file byte for byte (%.17g round-trips doubles).
  EXPECT_EQ(formats::gains_to_text(*g), text);
}

TEST_F(GainsFile, TruncatedRefused) {
  const std::string t = text.substr(0, text.size() / 2);
  expect_refused([&] { formats::parse_gains("trunc.toml", t, site); },
                 {"trunc.toml", "checksum", "truncated"});
}

TEST_F(GainsFile, WrongChecksumRefused) {
  // One digit changed in the body, checksum left as it was.
  std::string t = text;
  const auto pos = t.find("k0 = [\n  [") + 10;
  t[pos] = t[pos] == '1' ? '2' : '1';
  expect_refused([&] { formats::parse_gains("edited.toml", t, site); }, {"checksum.sha256", "does not match"});
}

TEST_F(GainsFile, NonFiniteValueRefused) {
  std::string t = text;
  const auto pos = t.find("k0 = [\n  [") + 10;
  const auto end = t.find(',', pos);
  t.replace(pos, end - pos, "nan");
  expect_refused([&] { formats::parse_gains("nan.toml", reseal(t), site); }, {"gpc.k0[0][0]", "finite"});
}

TEST_F(GainsFile, WrongDimensionsRefused) {
  const std::string t = reseal(replace_once(text, "n_rows = 70", "n_rows = 71"));
  expect_refused([&] { formats::parse_gains("dims.toml", t, site); }, {"dimensions.n_rows", "71"});
  // A site with one pool fewer: the gains do not fit it.
  control::PlantModel two = site;
  two.n_pools = 2;
  expect_refused([&] { formats::parse_gains("g.toml", text, two); }, {"provenance.model_hash"});
  const std::string t2 = reseal(replace_once(text, "n_pools = 3", "n_pools = 2"));
  expect_refused([&] { formats::parse_gains("g.toml", t2, site); },
                 {"dimensions.n_pools", "the site has 3 pools"});
}

TEST_F(GainsFile, WrongModelHashRefused) {
  control::PlantModel other = site;
  other.pools[1].elements[0].tau_s = 46.0;
  expect_refused([&] { formats::parse_gains("g.toml", text, other); },
                 {"provenance.model_hash", "another plant model"});
}

TEST_F(GainsFile, WrongTsRefused) {
  expect_refused([&] { formats::parse_gains("g.toml", text, site, 5.0); }, {"dimensions.ts_s", "5 s"});
}

TEST_F(GainsFile, WrongSchemaRefused) {
  const std::string t = reseal(replace_once(text, "schema_version = 2", "schema_version = 9"));
  expect_refused([&] { formats::parse_gains("g.toml", t, site); }, {"provenance.schema_version", "is 9"});
}

// The reference trajectory: absent from a design without one (the shipped file), written and read
// back exactly when there is one, refused when negative or of the wrong length.
TEST_F(GainsFile, ReferenceTrajectoryRoundTripsAndIsChecked) {
  auto g = formats::load_gains(path, site, 10.0);
  EXPECT_EQ(text.find("reference_tau_s"), std::string::npos);
  for (int p = 0; p < 3; ++p) EXPECT_EQ(g->reference_tau_s[static_cast<std::size_t>(p)], 0.0);
  const std::string t = with_gpc_keys("reference_tau_s = [60, 45.5, 0]\n");
  auto r = formats::parse_gains("ref.toml", t, site);
  EXPECT_EQ(r->reference_tau_s[0], 60.0);
  EXPECT_EQ(r->reference_tau_s[1], 45.5);
  EXPECT_EQ(r->reference_tau_s[2], 0.0);
  const std::string back = formats::gains_to_text(*r);
  EXPECT_NE(back.find("reference_tau_s = [60, 45.5, 0]"), std::string::npos) << back.substr(0, 2000);
  EXPECT_EQ(formats::parse_gains("back.toml", back, site)->reference_tau_s[1], 45.5);
  const std::string neg = with_gpc_keys("reference_tau_s = [60, -1, 0]\n");
  expect_refused([&] { formats::parse_gains("neg.toml", neg, site); }, {"gpc.reference_tau_s[1]", ">= 0"});
  const std::string two = with_gpc_keys("reference_tau_s = [60, 60]\n");
  expect_refused([&] { formats::parse_gains("two.toml", two, site); }, {"gpc.reference_tau_s", "3 entries"});
}

// Plain GPC's disturbance model: the same — absent from a design without it (the shipped file: the
// residual held), written and read back exactly, refused when negative, a filter without it or not
// faster than it, or of the wrong length. The controller refuses the same values handed to it directly.
TEST_F(GainsFile, DisturbanceModelRoundTripsAndIsChecked) {
  auto g = formats::load_gains(path, site, 10.0);
  EXPECT_EQ(text.find("disturbance_tau_s"), std::string::npos);
  for (int p = 0; p < 3; ++p) EXPECT_EQ(g->disturbance_tau_s[static_cast<std::size_t>(p)], 0.0);
  auto with = [&](const std::string& keys) { return with_gpc_keys(keys); };
  auto r = formats::parse_gains(
      "d.toml", with("disturbance_tau_s = [180, 0, 300.5]\ndisturbance_filter_tau_s = [20, 0, 0]\n"), site);
  EXPECT_EQ(r->disturbance_tau_s[0], 180.0);
  EXPECT_EQ(r->disturbance_tau_s[1], 0.0);
  EXPECT_EQ(r->disturbance_tau_s[2], 300.5);
  EXPECT_EQ(r->disturbance_filter_tau_s[0], 20.0);
  const std::string back = formats::gains_to_text(*r);
  EXPECT_NE(back.find("disturbance_tau_s = [180, 0, 300.5]\ndisturbance_filter_tau_s = [20, 0, 0]"),
            std::string::npos)
      << back.substr(0, 2000);
  EXPECT_EQ(formats::parse_gains("back.toml", back, site)->disturbance_tau_s[2], 300.5);
  expect_refused([&] { formats::parse_gains("n.toml", with("disturbance_tau_s = [180, -1, 0]\n"), site); },
                 {"gpc.disturbance_tau_s[1]", ">= 0"});
  expect_refused(
      [&] { formats::parse_gains("f.toml", with("disturbance_filter_tau_s = [0, 0, 20]\n"), site); },
      {"gpc.disturbance_filter_tau_s[2]", "needs disturbance_tau_s > 0"});
  expect_refused(
      [&] {
        formats::parse_gains("s.toml",
                            with("disturbance_tau_s = [60, 60, 60]\ndisturbance_filter_tau_s = [0, 60, 0]\n"),
                            site);
      },
      {"gpc.disturbance_filter_tau_s[1]", "below disturbance_tau_s"});
  expect_refused([&] { formats::parse_gains("w.toml", with("disturbance_tau_s = [60, 60]\n"), site); },
                 {"gpc.disturbance_tau_s", "3 entries"});
  control::Gains bad = *g;
  bad.disturbance_tau_s[1] = 60.0;
  bad.disturbance_filter_tau_s[1] = 90.0;
  control::Controller c;
  std::string err;
  EXPECT_FALSE(c.init(site, bad, &err));
  EXPECT_NE(err.find("pool 2: disturbance_filter_tau_s must be below disturbance_tau_s"), std::string::npos)
      << err;
}

// Item 3 of issue 20: a wrong number is refused whatever the checksum says. The PI's gains are
// finite and within (0, 1000] (kp) and [Ts / 10, 1 day] (ti_s)...
TEST_F(GainsFile, PiGainsOutsideTheirBoundsAreRefusedWhateverTheChecksum) {
  const std::string kp_line = "kp = [0.77372440306113288, ";
  const std::string ti_line = "ti_s = [13.181863275860417, ";
  for (const char* kp : {"-0.77372440306113288", "0", "1e300"}) {
    const std::string t = reseal(replace_once(text, kp_line, std::string("kp = [") + kp + ", "));
    expect_refused([&] { formats::parse_gains("kp.toml", t, site); },
                   {"kp.toml", "pi.kp[0]", "must be in (0, 1000]"});
  }
  for (const char* ti : {"1e-300", "0.5", "1e9"}) {
    const std::string t = reseal(replace_once(text, ti_line, std::string("ti_s = [") + ti + ", "));
    expect_refused([&] { formats::parse_gains("ti.toml", t, site); },
                   {"ti.toml", "pi.ti_s[0]", "must be in [1, 86400]"});
  }
}

// ... and so is every other plain number of the file: time constants at most a day, poles where a
// canal's and a stable observer's are, weights and matrix entries within their ranges, and the
// numbers that follow from the site (element coefficients, the rows' layout and disturbance
// prediction) equal to what the site gives.
TEST_F(GainsFile, OtherNumbersOutsideTheirBoundsAreRefused) {
  struct Case {
    std::string from, to;
    std::vector<std::string> expect;
  };
  const std::vector<Case> cases = {
      {"estimate_lpf_tau_s = 60", "estimate_lpf_tau_s = 1e9", {"observer.estimate_lpf_tau_s", "86400"}},
      {"residual_pole_rad_s = [0, ",
       "residual_pole_rad_s = [5, ",
       {"observer.residual_pole_rad_s[0]", "[0, 1]"}},
      {"poles_rad_s = [[-0.80000000000000004, ",
       "poles_rad_s = [[-1e4, ",
       {"observer.poles_rad_s[0][0]", "[-100, 0)"}},
      {"rate_step_interval_s = 360", "rate_step_interval_s = 0", {"observer.rate_step_interval_s", "(0, "}},
      {"delta = [1111, ", "delta = [0, ", {"gpc.delta[0]", "(0, 1e+09]"}},
      {"lambda = [2000, ", "lambda = [1e300, ", {"gpc.lambda[0]", "(0, 1e+09]"}},
      {"control_horizon = [15, ", "control_horizon = [100000, ", {"gpc.control_horizon[0]", "1..64"}},
      {"element_coef = [0.0035000000000000001, ",
       "element_coef = [0.0036, ",
       {"dimensions.element_coef[0]", "the site's element"}},
      {"row_j = [1, 2, ", "row_j = [1, 3, ", {"gpc.row_j[1]", "j = 2"}},
      {"row_decay = [1, ", "row_decay = [0.5, ", {"gpc.row_decay[0]", "the residual pole"}},
      {"itse = [26.963030671062835, ", "itse = [-1, ", {"pi.itse[0]", ">= 0"}},
  };
  for (const auto& c : cases) {
    const std::string t = reseal(replace_once(text, c.from, c.to));
    try {
      formats::parse_gains("g.toml", t, site);
      ADD_FAILURE() << "accepted: " << c.to;
    } catch (const formats::ConfigError& e) {
      const std::string m = e.what();
      for (const auto& f : c.expect) EXPECT_NE(m.find(f), std::string::npos) << c.to << ": " << m;
    }
  }
  // A matrix entry beyond +-1e6.
  std::string t = text;
  const auto pos = t.find("k0 = [\n  [") + 10;
  t.replace(pos, t.find(',', pos) - pos, "2e6");
  expect_refused([&] { formats::parse_gains("big.toml", reseal(t), site); }, {"gpc.k0[0]", "1e+06"});
}

// A gains file must stabilise its own model: the nominal closed loop of every law it carries, on the
// site's model, has spectral radius < 1 (the shipped three do), and a file whose numbers are each
// within their bounds but do not stabilise the model is refused whatever its checksum (gains_to_text
// writes a valid one): a PI gain, the GPC's first-move gains, a GPI observer's gain.
TEST_F(GainsFile, EveryShippedFileStabilisesItsModel) {
  for (const auto& [site_file, gains_file] :
       {std::pair{"site.toml", "gains.toml"}, std::pair{"site.toml", "gains-paper.toml"},
        std::pair{"identified/site.toml", "identified/gains.toml"}}) {
    const auto s = formats::load_site(test::site_file(site_file));
    const auto g = formats::load_gains(test::site_file(gains_file), s, 10.0);
    control::ClosedLoopRadii cl;
    std::string err;
    ASSERT_TRUE(control::closed_loop_radii(s, *g, &cl, &err)) << err;
    EXPECT_LT(cl.gpc, 1.0) << gains_file;
    EXPECT_GT(cl.gpc, 0.5) << gains_file;  // a real, slow canal loop
    EXPECT_LT(cl.gpc_gpi, 1.0) << gains_file;
    EXPECT_LT(cl.observers, 1.0) << gains_file;
    EXPECT_LT(cl.pi, 1.0) << gains_file;
    EXPECT_GT(cl.pi, 0.5) << gains_file;
  }
  // acequia-design's own figures for these files ("nominal closed-loop spectral radius"), to its
  // six printed digits; tests/test_design.cpp compares with the designer's report at full precision.
  control::ClosedLoopRadii cl;
  std::string err;
  ASSERT_TRUE(control::closed_loop_radii(site, *formats::load_gains(path, site), &cl, &err)) << err;
  EXPECT_NEAR(cl.gpc, 0.931457, 1e-6);
}

TEST_F(GainsFile, AFileThatDoesNotStabiliseItsModelIsRefusedWhateverTheChecksum) {
  const auto good = formats::load_gains(path, site, 10.0);
  {  // pool 1's PI ten times as stiff: still within (0, 1000]
    control::Gains g = *good;
    g.pi_kp[0] *= 10.0;
    expect_refused([&] { formats::parse_gains("pi.toml", formats::gains_to_text(g), site); },
                   {"pi.toml", "pi.kp", "does not stabilise the site's model", "PI", ">= 1"});
  }
  {  // the GPC's first-move gains (and pattern 0, which must equal them) twenty times as large
    control::Gains g = *good;
    g.k0 *= 20.0;
    for (int gi = 0; gi < g.n_gates; ++gi)
      for (int r = 0; r < g.n_rows; ++r)
        g.k_pattern[(static_cast<std::size_t>(gi) * static_cast<std::size_t>(g.n_rows)) + static_cast<std::size_t>(r)] = g.k0(gi, r);
    expect_refused([&] { formats::parse_gains("gpc.toml", formats::gains_to_text(g), site); },
                   {"gpc.toml", "gpc.k0", "does not stabilise the site's model", "GPC", ">= 1"});
  }
  {  // pool 2's observer over-corrected: its error dynamics leave the unit circle
    control::Gains g = *good;
    g.obs_l[1] = Eigen::Vector3d(2.5, 0.0, 0.0);
    expect_refused([&] { formats::parse_gains("obs.toml", formats::gains_to_text(g), site); },
                   {"obs.toml", "observer.l[1]", "pool 2's GPI observer", ">= 1"});
  }
}

TEST_F(GainsFile, UnknownKeyRefused) {
  const std::string t = reseal(replace_once(text, "[pi]\n", "[pi]\nkd = [1, 2, 3]\n"));
  expect_refused([&] { formats::parse_gains("g.toml", t, site); }, {"pi.kd", "not a known key"});
}

// What a controller file leaves out takes the paper's values.
TEST(Controller, PaperValuesAreTheDefaults) {
  const auto site = formats::load_site(test::site_path());
  const std::string p =
      write_tmp("ctl_min.toml",
                "[design]\nname = \"minimal\"\n[pi]\ngate = [1, 2, 3]\nitse_step_m = [0.1, 0.1, 0.05]\n");
  const auto s = formats::load_design_settings(p, site);
  EXPECT_EQ(s.ts_s, 10.0);
  EXPECT_EQ(s.sensor_period_s, 1.0);
  for (int i = 0; i < 3; ++i) {
    const auto k = static_cast<std::size_t>(i);
    EXPECT_EQ(s.horizon[k], 15);
    EXPECT_EQ(s.delta[k], 1111.0);
    EXPECT_EQ(s.lambda[k], 4444.0);
    EXPECT_EQ(s.obs_poles[k][0], -0.8);
    EXPECT_EQ(s.reference_tau_s[k], 0.0);    // a step target, as the paper
    EXPECT_EQ(s.disturbance_tau_s[k], 0.0);  // plain GPC holds the residual
    EXPECT_EQ(s.disturbance_filter_tau_s[k], 0.0);
  }
  EXPECT_EQ(s.estimate_lpf_tau_s, 60.0);
}
