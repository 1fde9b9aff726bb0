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
  plant_ = plant;
  s_ = s;
  h_ = s.fine_step_s;
  h_ns_ = std::llround(h_ * 1e9);
  if (!sim_.configure(plant, h_, err)) return false;
  if (events.size() > static_cast<std::size_t>(kMaxEvents)) {
    *err = fmt::format("{} plant events, at most {}", events.size(), kMaxEvents);
    return false;
  }
  std::vector<PlantEvent> ev = events;
  std::stable_sort(ev.begin(), ev.end(),
                   [](const PlantEvent& a, const PlantEvent& b) { return a.t_s < b.t_s; });
  n_events_ = static_cast<int>(ev.size());
  for (std::size_t i = 0; i < ev.size(); ++i) events_[i] = ev[i];
  next_event_ = 0;
  k_ = 0;
  for (int g = 0; g < plant.n_gates; ++g) {
    pos_[idx(g)] = target_[idx(g)] = plant.gates[idx(g)].opening_op_m;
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
  return plant_.pools[idx(p)].level_op_m + sim_.level(p);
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
      break;
    case EventKind::kGateDrift:
      drift_[i] = e.value;
      break;
    case EventKind::kGateFault:
      afault_[i] = true;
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
  const double t = time_s();
  while (next_event_ < n_events_ && events_[idx(next_event_)].t_s <= t + 1e-9)
    apply(events_[idx(next_event_++)]);
  // Gate motors: travel towards the target at the rate limit; the plant sees the opening held
  // over the fine step (the motor's ramp sampled at h).
  std::array<double, hal::kMaxGates> u{};
  for (int g = 0; g < plant_.n_gates; ++g) {
    const std::size_t i = idx(g);
    const control::Gate& gt = plant_.gates[i];
    u[i] = pos_[i] - gt.opening_op_m;
    if (enabled_[i] && !stalled_[i] && !afault_[i] && !local_[i]) {
      const double step = gt.max_rate_m_s * h_;
      pos_[i] += std::clamp(target_[i] - pos_[i], -step, step);
    }
    pos_[i] = std::clamp(pos_[i] + drift_[i] * h_, gt.min_opening_m, gt.max_opening_m);
  }
  sim_.step(u.data(), q_.data());
  ++k_;
}

hal::Status SimCanal::read_inputs(hal::InputFrame& in) noexcept {
  if (hang_s_ > 0.0) {  // injected fault: a driver that blocks (never happens in a healthy HAL)
    timespec ts{static_cast<time_t>(hang_s_), static_cast<long>((hang_s_ - std::floor(hang_s_)) * 1e9)};
    hang_s_ = 0.0;
    nanosleep(&ts, nullptr);
  }
  const std::int64_t now = time_ns();
  in.stamp_ns = now;
  for (int p = 0; p < plant_.n_pools; ++p) {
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
  for (int g = 0; g < plant_.n_gates; ++g) {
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
  ++health_.reads;
  return hal::Status::kOk;
}

hal::Status SimCanal::write_outputs(const hal::OutputFrame& out) noexcept {
  for (int g = 0; g < plant_.n_gates; ++g) {
    const std::size_t i = idx(g);
    const double t = out.gates[i].target_m;
    if (!std::isfinite(t)) {  // an actuator refuses garbage and stops
      enabled_[i] = false;
      ++health_.write_errors;
      continue;
    }
    enabled_[i] = out.gates[i].enable;
    if (enabled_[i]) target_[i] = t;
  }
  ++health_.writes;
  return hal::Status::kOk;
}

void SimCanal::enter_safe_state() noexcept {
  for (int g = 0; g < plant_.n_gates; ++g) enabled_[idx(g)] = false;
}

}  // namespace acequia::sim_hal
