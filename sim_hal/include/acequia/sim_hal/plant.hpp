#pragma once
// The water behind the simulated HAL. As in ArduPilot's SITL, the simulated board (SimCanal: gate
// motors, sensor noise and quantisation, device faults) is a complete HAL bound to a separate physics
// model, a Plant. Two plants exist:
//   linear        the Eq. 10 transfer functions (control::ChainSim), exact for inputs held over each
//                 step, stepped at SimCanal's fine step: today's behaviour bit for bit;
//   saint-venant  the Preissmann solver of saint_venant.hpp over a hydraulics.toml, stepped at its
//                 own dt (a whole multiple of the fine step; 1 s for PAC-UPC).
// Adding a plant = one class + one row in the registry (plant.cpp).
//
// Over one plant step SimCanal hands over the gate openings twice (GateInputs): as the mean of the
// openings held over the fine steps (what a zero-order-hold model such as Eq. 10 wants) and as the
// openings reached at the end of the step (what the Preissmann scheme wants: it weights the end by
// theta and the start by 1 - theta, so a ramping gate is seen at its mean over the step to within
// (theta - 1/2) dt; the mean of the held openings fed as the end value would lag by (1 - theta) dt).
// Offtake inputs are the scenario's, in the linear site's units (site.toml: the offtake element of
// a pool); each plant maps them to its own physics (SaintVenantPlant below).
//
// Levels are absolute: the site's level convention (level_op_m), for the hydraulic plant the depth
// above the local bed at the pool's downstream end (docs/HYDRAULICS.md).
//
// Life cycle: make_plant() (allocates, may fail), then step() repeatedly: noexcept, no allocation,
// no locks, no I/O. A refused step (a pool running dry, near-critical flow, Newton failing) keeps
// the last good levels, error() says why naming pool, node and time, and the plant stays failed.
#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>

#include "acequia/control/chain_sim.hpp"
#include "acequia/control/model.hpp"
#include "acequia/sim_hal/saint_venant.hpp"

namespace acequia::sim_hal {

enum class PlantKind : std::uint8_t { kLinear, kSaintVenant };
const char* plant_kind_name(PlantKind k) noexcept;                 // "linear", "saint-venant"
bool parse_plant_kind(std::string_view s, PlantKind* k) noexcept;  // by name
std::string plant_kind_names();                                    // "linear, saint-venant"
bool plant_needs_hydraulics(PlantKind k) noexcept;

struct PlantSettings {
  double fine_step_s = 0.1;  // the simulated HAL's step; a plant's own step is a whole multiple of it
  // Operating flow as a multiple of the nominal one (the hydraulic plant's robustness runs). The
  // linear plant has one operating point and refuses anything but 1.
  double flow_scale = 1.0;
  // The linear plant only (S5): every element gain and every dead time scaled against the site.
  double gain_scale = 1.0;
  double delay_scale = 1.0;
};

// Gate openings (absolute, m, per gate) over one plant step.
struct GateInputs {
  const double* mean_m = nullptr;  // mean of the openings held over the step's fine steps
  const double* end_m = nullptr;   // reached at the end of the step
};

class Plant {
 public:
  virtual ~Plant() = default;
  [[nodiscard]] virtual PlantKind kind() const noexcept = 0;
  [[nodiscard]] virtual int n_pools() const noexcept = 0;
  [[nodiscard]] virtual int n_gates() const noexcept = 0;
  [[nodiscard]] virtual double step_s() const noexcept = 0;  // its own step
  // Where it starts: at rest at its operating point, with gate g at this opening.
  [[nodiscard]] virtual double initial_opening_m(int g) const noexcept = 0;
  // RT-safe. One step with these openings; offtake: per pool (site units), nullptr for none.
  // False when the plant refuses to go on (error() says why).
  [[nodiscard]] virtual bool step(const GateInputs& open, const double* offtake) noexcept = 0;
  // RT-safe. True absolute level of pool p at time_s() (after the last accepted step).
  [[nodiscard]] virtual double level_m(int p) const noexcept = 0;
  [[nodiscard]] virtual double time_s() const noexcept = 0;
  // RT-safe. nullptr while all is well; after a refused step the reason, naming pool, node, time.
  [[nodiscard]] virtual const char* error() const noexcept = 0;
  // RT-safe. Events worth a log line that do not stop the plant (a gate whose heads reversed):
  // how many so far and the latest as text.
  [[nodiscard]] virtual long notices() const noexcept { return 0; }
  [[nodiscard]] virtual const char* notice() const noexcept { return ""; }
  // Non-RT. One line for a log: what runs, at which operating point.
  [[nodiscard]] virtual std::string describe() const = 0;
  // Non-RT (configure time). Whether an offtake event of `value` on pool p can be applied.
  virtual bool check_offtake(int pool, double value, std::string* err) const {
    (void)pool;
    (void)value;
    (void)err;
    return true;
  }
};

// The Eq. 10 plant: ChainSim at the fine step, inputs held over each step (their mean, which over
// one fine step is the held value itself). Bit-identical to the simulated HAL before plants existed.
class LinearPlant final : public Plant {
 public:
  // `site` perturbed by settings.gain_scale / delay_scale is the true plant.
  bool configure(const control::PlantModel& site, const PlantSettings& s, std::string* err);

  [[nodiscard]] PlantKind kind() const noexcept override { return PlantKind::kLinear; }
  [[nodiscard]] int n_pools() const noexcept override { return model_.n_pools; }
  [[nodiscard]] int n_gates() const noexcept override { return model_.n_gates; }
  [[nodiscard]] double step_s() const noexcept override { return h_; }
  [[nodiscard]] double initial_opening_m(int g) const noexcept override {
    return model_.gates[idx(g)].opening_op_m;
  }
  [[nodiscard]] bool step(const GateInputs& open, const double* offtake) noexcept override;
  [[nodiscard]] double level_m(int p) const noexcept override {
    return model_.pools[idx(p)].level_op_m + sim_.level(p);
  }
  [[nodiscard]] double time_s() const noexcept override { return static_cast<double>(sim_.steps()) * h_; }
  [[nodiscard]] const char* error() const noexcept override { return nullptr; }
  [[nodiscard]] std::string describe() const override;
  [[nodiscard]] const control::PlantModel& model() const noexcept { return model_; }

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  control::PlantModel model_;
  control::ChainSim sim_;
  double h_ = 0.1;
  double gain_scale_ = 1.0, delay_scale_ = 1.0;
  std::array<double, control::kMaxGates> u_{};
};

// The Saint-Venant plant over a hydraulics file, for a site whose pools and gates it describes one
// for one. What it adds to the solver:
// - Operating point at flow_scale s: the flow Q = s * Q_nom, Q_nom the spill of init_steady at the
//   file's operating openings. The spillway crest is set so that it passes Q at pool N's operating
//   level (a fixed crest passes one flow at one level: without resetting it pool N could not sit at
//   its setpoint at another flow); the reservoir stays at the file's level; the gate openings are
//   solved (Newton on init_steady, finite-difference Jacobian) so that every pool is at the site's
//   level_op_m to 1e-9 m. Done at every s, 1 included (the file's own point is within 1 mm).
// - Offtakes: the scenario's value v (site units: the pool's offtake element lowers an uncontrolled
//   level at b1 * v m/s at first) becomes the outflow q = v |b1| A, A the pool's surface area at the
//   operating point, so the same scenario drains the same volume rate and starts the same mean dh/dt.
//   With the pool's offtake_event = "orifice" (hydraulics.toml) v opens the pool's offtake orifice
//   instead, by the opening that passes q at the operating level (the flow then falls with the level).
// - Steps at the solver's dt with the openings reached at the end of each step (see GateInputs).
class SaintVenantPlant final : public Plant {
 public:
  bool configure(const control::PlantModel& site, const Hydraulics& h, const PlantSettings& s,
                 std::string* err);

  [[nodiscard]] PlantKind kind() const noexcept override { return PlantKind::kSaintVenant; }
  [[nodiscard]] int n_pools() const noexcept override { return sv_.n_pools(); }
  [[nodiscard]] int n_gates() const noexcept override { return sv_.n_gates(); }
  [[nodiscard]] double step_s() const noexcept override { return sv_.dt_s(); }
  [[nodiscard]] double initial_opening_m(int g) const noexcept override { return open0_[idx(g)]; }
  [[nodiscard]] bool step(const GateInputs& open, const double* offtake) noexcept override;
  [[nodiscard]] double level_m(int p) const noexcept override { return sv_.level_m(p); }
  [[nodiscard]] double time_s() const noexcept override { return sv_.time_s(); }
  [[nodiscard]] const char* error() const noexcept override { return sv_.failed() ? sv_.error() : nullptr; }
  [[nodiscard]] long notices() const noexcept override { return sv_.notices(); }
  [[nodiscard]] const char* notice() const noexcept override { return sv_.notice(); }
  [[nodiscard]] std::string describe() const override;
  bool check_offtake(int pool, double value, std::string* err) const override;

  [[nodiscard]] const SaintVenant& solver() const noexcept { return sv_; }
  [[nodiscard]] const Hydraulics& hydraulics() const noexcept { return h_; }  // as run (crest, modes)
  [[nodiscard]] double nominal_flow_m3_s() const noexcept { return q_nom_; }
  [[nodiscard]] double operating_flow_m3_s() const noexcept { return q_op_; }
  [[nodiscard]] double surface_area_m2(int p) const noexcept { return area_[idx(p)]; }
  // Per unit of the scenario's offtake value: the outflow, and the orifice opening passing it at the
  // operating level (0 when the pool's offtake_event is "flow").
  [[nodiscard]] double offtake_flow_per_unit_m3_s(int p) const noexcept { return q_unit_[idx(p)]; }
  [[nodiscard]] double offtake_opening_per_unit_m(int p) const noexcept { return a_unit_[idx(p)]; }
  [[nodiscard]] OfftakeEvent offtake_event(int p) const noexcept { return h_.pools[idx(p)].offtake_event; }

 private:
  static std::size_t idx(int i) noexcept { return static_cast<std::size_t>(i); }
  bool solve_operating_point(const control::PlantModel& site, double flow_scale, std::string* err);
  SaintVenant sv_;
  Hydraulics h_;
  double q_nom_ = 0.0, q_op_ = 0.0, flow_scale_ = 1.0;
  std::array<double, SaintVenant::kMaxChainPools> open0_{}, area_{}, q_unit_{}, a_unit_{}, off_in_{};
};

// The registry: a plant of this kind for this site (and hydraulics, for plants that need one;
// nullptr otherwise). nullptr with *err saying why (naming the setting) if it cannot be made.
std::unique_ptr<Plant> make_plant(PlantKind kind, const control::PlantModel& site,
                                  const Hydraulics* hydraulics, const PlantSettings& settings,
                                  std::string* err);

}  // namespace acequia::sim_hal
