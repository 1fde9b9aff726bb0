#include "acequia/sim_hal/sim_canal.hpp"

#include <fmt/format.h>

#include <time.h>

#include <algorithm>
#include <cmath>
#include <limits>

namespace acequia::sim_hal {

namespace {
struct KindName {
  EventKind k;
  const char* n;
};
constexpr KindName kKinds[] = {
    {EventKind::kOfftake, "offtake"},          {EventKind::kSensorStuck, "sensor_stuck"},
    {EventKind::kSensorNan, "sensor_nan"},     {EventKind::kSensorSpike, "sensor_spike"},
    {EventKind::kSensorStale, "sensor_stale"}, {EventKind::kSensorOk, "sensor_ok"},
    {EventKind::kGateStall, "gate_stall"},     {EventKind::kGateOk, "gate_ok"},
    {EventKind::kGateDrift, "gate_drift"},     {EventKind::kGateFault, "gate_fault"},
    {EventKind::kGateLocal, "gate_local"},     {EventKind::kGateRemote, "gate_remote"},
    {EventKind::kHalHang, "hal_hang"},
};
}  // namespace

bool is_gate_event(EventKind k) noexcept {
  return k == EventKind::kGateStall || k == EventKind::kGateOk || k == EventKind::kGateDrift ||
         k == EventKind::kGateFault || k == EventKind::kGateLocal || k == EventKind::kGateRemote;
}

const char* event_kind_name(EventKind k) noexcept {
  for (const auto& e : kKinds)
    if (e.k == k) return e.n;
  return "?";
}

bool parse_event_kind(const std::string& s, EventKind* k) noexcept {
  for (const auto& e : kKinds)
    if (s == e.n) {
      *k = e.k;
      return true;
    }
  return false;
}

bool SimCanal::configure(const control::PlantModel& plant, const SimSettings& s,
                         const std::vector<PlantEvent>& events, std::string* err) {
  PlantSettings ps;
  ps.fine_step_s = s.fine_step_s;
  std::unique_ptr<Plant> p = make_plant(PlantKind::kLinear, plant, nullptr, ps, err);
  if (!p) return false;
  return configure(plant, std::move(p), s, events, err);
}

bool SimCanal::configure(const control::PlantModel& site, std::unique_ptr<Plant> plant, const SimSettings& s,
                         const std::vector<PlantEvent>& events, std::string* err) {
  if (!plant) {
    *err = "no plant";
    return false;
  }
  if (plant->n_pools() != site.n_pools || plant->n_gates() != site.n_gates) {
    *err = fmt::format("the {} plant has {} pools / {} gates, the site '{}' {} / {}",
                       plant_kind_name(plant->kind()), plant->n_pools(), plant->n_gates(), site.site_name,
                       site.n_pools, site.n_gates);
    return false;
  }
  if (!(s.fine_step_s > 0.0)) {
    *err = fmt::format("fine step {} s must be > 0", s.fine_step_s);
    return false;
  }
  const double ratio = plant->step_s() / s.fine_step_s;
  const double m = std::round(ratio);
  if (m < 1.0 || std::abs(ratio - m) > 1e-9 * std::max(1.0, ratio)) {
    *err = fmt::format("the {} plant's step {} s is not a whole multiple of the fine step {} s",
                       plant_kind_name(plant->kind()), plant->step_s(), s.fine_step_s);
    return false;
  }
  if (events.size() > static_cast<std::size_t>(kMaxEvents)) {
    *err = fmt::format("{} plant events, at most {}", events.size(), kMaxEvents);
    return false;
  }
  for (const PlantEvent& e : events)
    if (e.kind == EventKind::kOfftake && !plant->check_offtake(e.index, e.value, err)) return false;
  site_ = site;
  plant_ = std::move(plant);
  m_ = static_cast<int>(m);
  sub_ = 0;
  failed_ = false;
  held_sum_.fill(0.0);
  held_mean_.fill(0.0);
  for (int p = 0; p < site.n_pools; ++p) level_prev_[idx(p)] = plant_->level_m(p);
  s_ = s;
  h_ = s.fine_step_s;
  h_ns_ = std::llround(h_ * 1e9);
  std::vector<PlantEvent> ev = events;
  std::stable_sort(ev.begin(), ev.end(),
                   [](const PlantEvent& a, const PlantEvent& b) { return a.t_s < b.t_s; });
  n_events_ = static_cast<int>(ev.size());
  for (std::size_t i = 0; i < ev.size(); ++i) events_[i] = ev[i];
  next_event_ = 0;
  k_ = 0;
  for (int g = 0; g < site.n_gates; ++g) {
    pos_[idx(g)] = target_[idx(g)] = plant_->initial_opening_m(g);
    enabled_[idx(g)] = false;
    stalled_[idx(g)] = false;
    afault_[idx(g)] = false;
    local_[idx(g)] = false;
    drift_[idx(g)] = 0.0;
  }
  q_.fill(0.0);
  sfault_.fill(SensorFault::kNone);
  spike_.fill(0.0);
  counter_.fill(0);
  rng_.seed(s.seed);
  return true;
}

double SimCanal::true_level_m(int p) const noexcept {
  const double l = plant_->level_m(p);
  if (sub_ == 0) return l;  // at a plant step (always, for a plant stepping at the fine step)
  const double f = static_cast<double>(sub_) / static_cast<double>(m_);
  return l + f * (l - level_prev_[idx(p)]);
}

void SimCanal::apply(const PlantEvent& e) noexcept {
  const std::size_t i = idx(e.index);
  switch (e.kind) {
    case EventKind::kOfftake:
      q_[i] = e.value;
      break;
    case EventKind::kSensorStuck:
      sfault_[i] = SensorFault::kStuck;
      frozen_[i] = true_level_m(e.index);
      break;
    case EventKind::kSensorNan:
      sfault_[i] = SensorFault::kNan;
      break;
    case EventKind::kSensorSpike:
      spike_[i] = e.value;
      break;
    case EventKind::kSensorStale:
      sfault_[i] = SensorFault::kStale;
      frozen_[i] = true_level_m(e.index);
      break;
    case EventKind::kSensorOk:
      sfault_[i] = SensorFault::kNone;
      break;
    case EventKind::kGateStall:
      stalled_[i] = true;
      break;
    case EventKind::kGateOk:
      stalled_[i] = false;
      drift_[i] = 0.0;
      afault_[i] = false;
      afault_persists_[i] = false;
      break;
    case EventKind::kGateDrift:
      drift_[i] = e.value;
      break;
    case EventKind::kGateFault:
      afault_[i] = true;
      afault_persists_[i] = e.value != 0.0;
      break;
    case EventKind::kGateLocal:
      local_[i] = true;
      break;
    case EventKind::kGateRemote:
      local_[i] = false;
      break;
    case EventKind::kHalHang:
      hang_s_ = e.value;
      break;
  }
}

void SimCanal::advance() noexcept {
  if (failed_) return;  // the plant refused to go on: the canal stands still
  const double t = time_s();
  while (next_event_ < n_events_ && events_[idx(next_event_)].t_s <= t + 1e-9)
    apply(events_[idx(next_event_++)]);
  // Gate motors: travel towards the target at the rate limit; the plant sees the opening held
  // over the fine step (the motor's ramp sampled at h) -- for a plant with a longer step, the mean
  // of those over its step and the opening reached at its end.
  for (int g = 0; g < site_.n_gates; ++g) {
    const std::size_t i = idx(g);
    const control::Gate& gt = site_.gates[i];
    if (m_ == 1)
      held_mean_[i] = pos_[i];
    else
      held_sum_[i] += pos_[i];
    if (enabled_[i] && !stalled_[i] && !afault_[i] && !local_[i]) {
      const double step = gt.max_rate_m_s * h_;
      pos_[i] += std::clamp(target_[i] - pos_[i], -step, step);
    }
    pos_[i] = std::clamp(pos_[i] + drift_[i] * h_, gt.min_opening_m, gt.max_opening_m);
  }
  ++k_;
  if (++sub_ < m_) return;
  sub_ = 0;
  if (m_ > 1) {
    for (int g = 0; g < site_.n_gates; ++g) {
      held_mean_[idx(g)] = held_sum_[idx(g)] / static_cast<double>(m_);
      held_sum_[idx(g)] = 0.0;
    }
    for (int p = 0; p < site_.n_pools; ++p) level_prev_[idx(p)] = plant_->level_m(p);
  }
  // A refusal leaves the plant at its last good levels (sub_ = 0: no continuation is added).
  if (!plant_->step(GateInputs{held_mean_.data(), pos_.data()}, q_.data())) failed_ = true;
}

hal::Status SimCanal::read_inputs(hal::InputFrame& in) noexcept {
  if (hang_s_ > 0.0) {  // injected fault: a driver that blocks (never happens in a healthy HAL)
    timespec ts{static_cast<time_t>(hang_s_), static_cast<long>((hang_s_ - std::floor(hang_s_)) * 1e9)};
    hang_s_ = 0.0;
    nanosleep(&ts, nullptr);
  }
  const std::int64_t now = time_ns();
  in.stamp_ns = now;
  if (failed_) {
    // No water to measure any more: the last good levels, marked bad, no new measurement.
    for (int p = 0; p < site_.n_pools; ++p) {
      hal::LevelSample& ls = in.levels[idx(p)];
      ls.level_m = plant_->level_m(p);
      ls.counter = counter_[idx(p)];
      ls.stamp_ns = stamp_[idx(p)];
      ls.quality = hal::Quality::kBad;
    }
  }
  for (int p = 0; p < site_.n_pools && !failed_; ++p) {
    const std::size_t i = idx(p);
    hal::LevelSample& ls = in.levels[i];
    double v = true_level_m(p);
    if (s_.noise_std_m > 0.0) v += s_.noise_std_m * noise_(rng_);
    if (s_.quantum_m > 0.0) v = s_.quantum_m * std::round(v / s_.quantum_m);
    switch (sfault_[i]) {
      case SensorFault::kNone:
        break;
      case SensorFault::kStuck:
        v = frozen_[i];
        break;
      case SensorFault::kNan:
        v = std::numeric_limits<double>::quiet_NaN();
        break;
      case SensorFault::kStale:
        break;
    }
    if (spike_[i] != 0.0) {
      v += spike_[i];
      spike_[i] = 0.0;
    }
    if (sfault_[i] == SensorFault::kStale) {
      ls.level_m = frozen_[i];  // the device is silent: the last reading and its stamp remain
      ls.counter = counter_[i];
      ls.stamp_ns = stamp_[i];
    } else {
      ls.level_m = v;
      ls.counter = ++counter_[i];
      ls.stamp_ns = stamp_[i] = now;
    }
    ls.quality = hal::Quality::kGood;  // the device does not know it is wrong
  }
  for (int g = 0; g < site_.n_gates; ++g) {
    const std::size_t i = idx(g);
    hal::GateSample& gs = in.gates[i];
    gs.opening_m = pos_[i];
    gs.stamp_ns = now;
    gs.moving =
        enabled_[i] && !stalled_[i] && !afault_[i] && !local_[i] && std::abs(target_[i] - pos_[i]) > 1e-9;
    gs.fault = afault_[i];
    gs.local = local_[i];
    gs.quality = hal::Quality::kGood;
  }
  if (failed_) {
    ++health_.read_errors;
    return hal::Status::kError;
  }
  ++health_.reads;
  return hal::Status::kOk;
}

hal::Status SimCanal::write_outputs(const hal::OutputFrame& out) noexcept {
  for (int g = 0; g < site_.n_gates; ++g) {
    const std::size_t i = idx(g);
    const double t = out.gates[i].target_m;
    if (!std::isfinite(t)) {  // an actuator refuses garbage and stops
      enabled_[i] = false;
      ++health_.write_errors;
      continue;
    }
    enabled_[i] = out.gates[i].enable;
    if (enabled_[i]) target_[i] = t;
    // A drive clears its latched fault on the rising edge of the reset bit, unless the cause persists.
    if (out.gates[i].fault_reset && !reset_seen_[i] && afault_[i] && !afault_persists_[i]) afault_[i] = false;
    reset_seen_[i] = out.gates[i].fault_reset;
  }
  ++health_.writes;
  return hal::Status::kOk;
}

void SimCanal::enter_safe_state() noexcept {
  for (int g = 0; g < site_.n_gates; ++g) enabled_[idx(g)] = false;
}

}  // namespace acequia::sim_hal
