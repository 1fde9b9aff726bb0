#include "acequia/sim_hal/plant.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>

namespace acequia::sim_hal {

namespace {
using acequia::us;

// Small dense solve A x = b (n <= kMaxChainPools), partial pivoting; false when singular.
bool solve_small(int n,
                 std::array<std::array<double, SaintVenant::kMaxChainPools>, SaintVenant::kMaxChainPools> a,
                 std::array<double, SaintVenant::kMaxChainPools>* b) {
  auto& x = *b;
  for (int c = 0; c < n; ++c) {
    int piv = c;
    for (int r = c + 1; r < n; ++r)
      if (std::fabs(a[us(r)][us(c)]) > std::fabs(a[us(piv)][us(c)])) piv = r;
    if (!(std::fabs(a[us(piv)][us(c)]) > 0.0)) return false;
    std::swap(a[us(piv)], a[us(c)]);
    std::swap(x[us(piv)], x[us(c)]);
    for (int r = c + 1; r < n; ++r) {
      const double f = a[us(r)][us(c)] / a[us(c)][us(c)];
      for (int k = c; k < n; ++k) a[us(r)][us(k)] -= f * a[us(c)][us(k)];
      x[us(r)] -= f * x[us(c)];
    }
  }
  for (int r = n - 1; r >= 0; --r) {
    double s = x[us(r)];
    for (int k = r + 1; k < n; ++k) s -= a[us(r)][us(k)] * x[us(k)];
    x[us(r)] = s / a[us(r)][us(r)];
  }
  return true;
}
}  // namespace

// ---- LinearPlant ----

bool LinearPlant::configure(const control::PlantModel& site, const PlantSettings& s, std::string* err) {
  if (s.flow_scale != 1.0) {
    *err = fmt::format(
        "flow_scale = {}: the linear plant has one operating point (Eq. 10); operating flows are the "
        "saint-venant plant's",
        s.flow_scale);
    return false;
  }
  if (!(s.gain_scale > 0.0) || !(s.delay_scale > 0.0)) {
    *err = fmt::format("gain_scale {} and delay_scale {} must be > 0", s.gain_scale, s.delay_scale);
    return false;
  }
  model_ = control::perturbed(site, s.gain_scale, s.delay_scale);
  gain_scale_ = s.gain_scale;
  delay_scale_ = s.delay_scale;
  h_ = s.fine_step_s;
  u_.fill(0.0);
  return sim_.configure(model_, h_, err);
}

bool LinearPlant::step(const GateInputs& open, const double* offtake) noexcept {
  // Deviations from the operating openings, exactly as the simulated HAL computed them before
  // plants existed (pos - opening_op over each fine step).
  for (int g = 0; g < model_.n_gates; ++g) u_[idx(g)] = open.mean_m[g] - model_.gates[idx(g)].opening_op_m;
  sim_.step(u_.data(), offtake);
  return true;
}

std::string LinearPlant::describe() const {
  std::string s = fmt::format("linear (Eq. 10 of site '{}', step {} s)", model_.site_name, h_);
  if (gain_scale_ != 1.0 || delay_scale_ != 1.0)
    s += fmt::format(", gains x{}, delays x{} against the site", gain_scale_, delay_scale_);
  return s;
}

// ---- SaintVenantPlant ----

bool SaintVenantPlant::solve_operating_point(const control::PlantModel& site, double flow_scale,
                                             std::string* err) {
  const int n = static_cast<int>(h_.pools.size());
  std::array<double, SaintVenant::kMaxChainPools> a{}, r{}, rt{}, at{};
  for (int g = 0; g < n; ++g)
    a[us(g)] = h_.operating.gate_opening_m.empty() ? site.gates[us(g)].opening_op_m
                                                   : h_.operating.gate_opening_m[us(g)];
  // The nominal flow: the file's operating point as it stands.
  {
    SaintVenant probe;
    if (!probe.configure(h_, err)) return false;
    if (!probe.init_steady(a.data(), nullptr, err)) {
      *err = "hydraulics: the nominal operating point: " + *err;
      return false;
    }
    q_nom_ = probe.spill_flow_m3_s();
  }
  q_op_ = flow_scale * q_nom_;
  // The spillway passes q_op at pool N's setpoint.
  SpillwaySpec& w = h_.spillway;
  const double head = std::pow(q_op_ / (w.cd * w.width_m * std::sqrt(2.0 * h_.g_m_s2)), 2.0 / 3.0);
  const double level_n = site.pools[us(n - 1)].level_op_m;
  w.crest_height_m = level_n - head;
  if (!(w.crest_height_m > 0.0)) {
    *err = fmt::format(
        "flow_scale = {}: {:.4f} m3/s over the spillway at pool {}'s level {} m needs a head of {:.4f} m, "
        "more than the depth",
        flow_scale, q_op_, n, level_n, head);
    return false;
  }
  if (!sv_.configure(h_, err)) return false;
  // Openings: Newton on init_steady's sensor levels against the setpoints.
  const auto eval = [&](const std::array<double, SaintVenant::kMaxChainPools>& x,
                        std::array<double, SaintVenant::kMaxChainPools>* res) {
    for (int g = 0; g < n; ++g)
      if (!(x[us(g)] > 0.0)) return false;
    std::string e;
    if (!sv_.init_steady(x.data(), nullptr, &e)) return false;
    for (int p = 0; p < n; ++p) (*res)[us(p)] = sv_.level_m(p) - site.pools[us(p)].level_op_m;
    return true;
  };
  const auto worst = [&](const std::array<double, SaintVenant::kMaxChainPools>& res) {
    double m = 0.0;
    for (int p = 0; p < n; ++p) m = std::max(m, std::fabs(res[us(p)]));
    return m;
  };
  for (int g = 0; g < n; ++g) a[us(g)] *= flow_scale;  // Q ~ a at a similar head
  if (!eval(a, &r)) {
    *err = fmt::format("flow_scale = {}: no steady flow from the starting openings", flow_scale);
    return false;
  }
  constexpr double kTol_m = 1e-9, kFd_m = 1e-6;
  bool ok = worst(r) < kTol_m;
  for (int it = 0; it < 50 && !ok; ++it) {
    std::array<std::array<double, SaintVenant::kMaxChainPools>, SaintVenant::kMaxChainPools> jac{};
    for (int g = 0; g < n; ++g) {
      std::array<double, SaintVenant::kMaxChainPools> ap = a;
      ap[us(g)] += kFd_m;
      if (!eval(ap, &rt)) {
        *err = fmt::format("flow_scale = {}: no steady flow near gate {} at {:.4f} m", flow_scale, g + 1,
                           ap[us(g)]);
        return false;
      }
      for (int p = 0; p < n; ++p) jac[us(p)][us(g)] = (rt[us(p)] - r[us(p)]) / kFd_m;
    }
    std::array<double, SaintVenant::kMaxChainPools> da{};
    for (int p = 0; p < n; ++p) da[us(p)] = -r[us(p)];
    if (!solve_small(n, jac, &da)) {
      *err = fmt::format("flow_scale = {}: the levels do not depend on the openings", flow_scale);
      return false;
    }
    const double w0 = worst(r);
    double lambda = 1.0;
    bool moved = false;
    for (int ls = 0; ls < 30; ++ls) {
      for (int g = 0; g < n; ++g) at[us(g)] = a[us(g)] + lambda * da[us(g)];
      if (eval(at, &rt) && worst(rt) < w0) {
        moved = true;
        break;
      }
      lambda *= 0.5;
    }
    if (!moved) break;
    a = at;
    r = rt;
    ok = worst(r) < kTol_m;
  }
  if (!ok) {
    *err = fmt::format(
        "flow_scale = {}: no gate openings put every pool at its operating level (closest: {:.3g} m off)",
        flow_scale, worst(r));
    return false;
  }
  for (int g = 0; g < n; ++g) {
    const control::Gate& gt = site.gates[us(g)];
    if (a[us(g)] < gt.min_opening_m || a[us(g)] > gt.max_opening_m) {
      *err = fmt::format(
          "flow_scale = {}: gate {} would have to stand at {:.4f} m, outside its travel [{}, {}] m",
          flow_scale, g + 1, a[us(g)], gt.min_opening_m, gt.max_opening_m);
      return false;
    }
  }
  // Leave the solver at exactly this operating point.
  if (!eval(a, &r)) {
    *err = fmt::format("flow_scale = {}: the operating point found does not hold", flow_scale);
    return false;
  }
  open0_ = a;
  return true;
}

bool SaintVenantPlant::configure(const control::PlantModel& site, const Hydraulics& h, const PlantSettings& s,
                                 std::string* err) {
  const int n = static_cast<int>(h.pools.size());
  if (site.n_pools != n || site.n_gates != static_cast<int>(h.gates.size())) {
    *err = fmt::format("hydraulics '{}' has {} pools and {} gates, the site '{}' {} and {}", h.name, n,
                       h.gates.size(), site.site_name, site.n_pools, site.n_gates);
    return false;
  }
  if (s.gain_scale != 1.0 || s.delay_scale != 1.0) {
    *err = fmt::format(
        "gain_scale = {}, delay_scale = {}: these perturb the linear plant; the saint-venant plant's gains "
        "and delays are its physics (use flow_scale)",
        s.gain_scale, s.delay_scale);
    return false;
  }
  if (!(s.flow_scale > 0.0 && s.flow_scale <= 3.0)) {
    *err = fmt::format("flow_scale must be in (0, 3], got {}", s.flow_scale);
    return false;
  }
  const double ratio = h.solver.dt_s / s.fine_step_s;
  const double m = std::round(ratio);
  if (m < 1.0 || std::fabs(ratio - m) > 1e-9 * std::max(1.0, ratio)) {
    *err = fmt::format(
        "hydraulics solver.dt_s = {} s must be a whole multiple of the simulated HAL's fine step {} s "
        "(sensors.fine_step_s)",
        h.solver.dt_s, s.fine_step_s);
    return false;
  }
  h_ = h;
  flow_scale_ = s.flow_scale;
  // A scenario's offtake on a pool with a site offtake element: prescribed flow unless the file asks
  // for the orifice.
  for (int p = 0; p < n; ++p)
    if (site.pools[us(p)].has_offtake && h_.pools[us(p)].offtake_event == OfftakeEvent::kFlow)
      h_.pools[us(p)].offtake.mode = OfftakeMode::kFlow;
  if (!solve_operating_point(site, s.flow_scale, err)) return false;
  for (int p = 0; p < n; ++p) {
    const PoolSpec& ps = h_.pools[us(p)];
    double area = 0.0;
    for (int j = 0; j + 1 < sv_.n_nodes(p); ++j) {
      const double b1 = ps.bottom_width_m + 2.0 * ps.side_slope * sv_.node_depth_m(p, j);
      const double b2 = ps.bottom_width_m + 2.0 * ps.side_slope * sv_.node_depth_m(p, j + 1);
      area += 0.5 * (sv_.node_x_m(p, j + 1) - sv_.node_x_m(p, j)) * (b1 + b2);
    }
    area_[us(p)] = area;
    q_unit_[us(p)] = 0.0;
    a_unit_[us(p)] = 0.0;
    if (!site.pools[us(p)].has_offtake) continue;
    q_unit_[us(p)] = std::fabs(site.pools[us(p)].offtake.b1) * area;
    if (ps.offtake_event == OfftakeEvent::kOrifice) {
      const double head = sv_.level_m(p) - ps.offtake.outlet_height_m;
      if (!(head > 0.0)) {
        *err = fmt::format("hydraulics pools[{}].offtake.outlet_height_m = {} m is above the operating level",
                           p, ps.offtake.outlet_height_m);
        return false;
      }
      a_unit_[us(p)] =
          q_unit_[us(p)] / (ps.offtake.cd * ps.offtake.width_m * std::sqrt(2.0 * h_.g_m_s2 * head));
    }
  }
  off_in_.fill(0.0);
  return true;
}

bool SaintVenantPlant::step(const GateInputs& open, const double* offtake) noexcept {
  const int n = sv_.n_pools();
  for (int p = 0; p < n; ++p) {
    const double v = offtake != nullptr ? offtake[p] : 0.0;
    off_in_[idx(p)] =
        v * (h_.pools[idx(p)].offtake_event == OfftakeEvent::kOrifice ? a_unit_[idx(p)] : q_unit_[idx(p)]);
  }
  return sv_.step(open.end_m, off_in_.data());
}

bool SaintVenantPlant::check_offtake(int pool, double value, std::string* err) const {
  if (h_.pools[idx(pool)].offtake_event == OfftakeEvent::kOrifice && value < 0.0) {
    *err = fmt::format(
        "offtake {} on pool {}: a negative offtake (an inflow) cannot open an orifice (hydraulics "
        "pools[{}].offtake_event = \"orifice\")",
        value, pool + 1, pool);
    return false;
  }
  return true;
}

std::string SaintVenantPlant::describe() const {
  std::string s =
      fmt::format("saint-venant ('{}', {} nodes, dx {} m, dt {} s, theta {}): flow {:.4f} m3/s", h_.name,
                  sv_.n_nodes_total(), h_.solver.dx_m, h_.solver.dt_s, h_.solver.theta, q_op_);
  if (flow_scale_ != 1.0) s += fmt::format(" (x{} of the nominal {:.4f})", flow_scale_, q_nom_);
  s += ", openings";
  for (int g = 0; g < sv_.n_gates(); ++g) s += fmt::format("{}{:.4f}", g == 0 ? " " : "/", open0_[idx(g)]);
  s += fmt::format(" m, spillway crest {:.4f} m, reservoir {:.4f} m", h_.spillway.crest_height_m,
                   sv_.reservoir_level_m(0.0));
  return s;
}

// ---- registry ----

namespace {
using Maker = std::unique_ptr<Plant> (*)(const control::PlantModel&, const Hydraulics*, const PlantSettings&,
                                         std::string*);

std::unique_ptr<Plant> make_linear(const control::PlantModel& site, const Hydraulics*, const PlantSettings& s,
                                   std::string* err) {
  auto p = std::make_unique<LinearPlant>();
  if (!p->configure(site, s, err)) return nullptr;
  return p;
}

std::unique_ptr<Plant> make_saint_venant(const control::PlantModel& site, const Hydraulics* h,
                                         const PlantSettings& s, std::string* err) {
  if (h == nullptr) {
    *err = "the saint-venant plant needs a hydraulics file (hydraulics.toml)";
    return nullptr;
  }
  auto p = std::make_unique<SaintVenantPlant>();
  if (!p->configure(site, *h, s, err)) return nullptr;
  return p;
}

struct Row {
  PlantKind kind;
  const char* name;
  bool needs_hydraulics;
  Maker make;
};
constexpr Row kRegistry[] = {
    {PlantKind::kLinear, "linear", false, &make_linear},
    {PlantKind::kSaintVenant, "saint-venant", true, &make_saint_venant},
};

const Row* row(PlantKind k) noexcept {
  for (const Row& r : kRegistry)
    if (r.kind == k) return &r;
  return nullptr;
}
}  // namespace

const char* plant_kind_name(PlantKind k) noexcept {
  const Row* r = row(k);
  return r != nullptr ? r->name : "?";
}

bool parse_plant_kind(std::string_view s, PlantKind* k) noexcept {
  for (const Row& r : kRegistry)
    if (s == r.name) {
      *k = r.kind;
      return true;
    }
  return false;
}

std::string plant_kind_names() {
  std::string s;
  for (const Row& r : kRegistry) s += (s.empty() ? "" : ", ") + std::string(r.name);
  return s;
}

bool plant_needs_hydraulics(PlantKind k) noexcept {
  const Row* r = row(k);
  return r != nullptr && r->needs_hydraulics;
}

std::unique_ptr<Plant> make_plant(PlantKind kind, const control::PlantModel& site,
                                  const Hydraulics* hydraulics, const PlantSettings& settings,
                                  std::string* err) {
  const Row* r = row(kind);
  if (r == nullptr) {
    *err = "unknown plant kind";
    return nullptr;
  }
  if (!(settings.fine_step_s > 0.0)) {
    *err = fmt::format("fine step {} s must be > 0", settings.fine_step_s);
    return nullptr;
  }
  return r->make(site, hydraulics, settings, err);
}

}  // namespace acequia::sim_hal
