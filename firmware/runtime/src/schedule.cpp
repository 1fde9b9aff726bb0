#include "acequia/runtime/schedule.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <fstream>
#include <sstream>

#include "acequia/config/toml_util.hpp"

namespace acequia::runtime {

std::vector<ScheduleEntry> load_schedule(const std::string& path, const control::PlantModel& site,
                                         double max_ramp_m_s) {
  std::ifstream f(path);
  if (!f) throw config::ConfigError(fmt::format("{}: cannot open file", path));
  std::vector<ScheduleEntry> out;
  std::string line;
  int n = 0;
  double last_t = -1.0;
  while (std::getline(f, line)) {
    ++n;
    if (line.empty() || line[0] == '#' || line.rfind("t_s", 0) == 0) continue;
    auto bad = [&](const std::string& what) {
      throw config::ConfigError(fmt::format("{}:{}: {}", path, n, what));
    };
    std::stringstream ss(line);
    std::vector<std::string> cells;
    for (std::string c; std::getline(ss, c, ',');) cells.push_back(c);
    if (cells.size() < 3 || cells.size() > 4) bad("expected t_s,pool,level_m[,ramp_m_s]");
    ScheduleEntry e;
    try {
      std::size_t used = 0;
      e.t_s = std::stod(cells[0], &used);
      e.pool = std::stoi(cells[1]) - 1;
      e.level_m = std::stod(cells[2]);
      e.ramp_m_s = cells.size() == 4 ? std::stod(cells[3]) : 0.0;
    } catch (const std::exception&) {
      bad("not a number");
    }
    if (!std::isfinite(e.t_s) || e.t_s < 0.0) bad(fmt::format("t_s must be >= 0, got {}", e.t_s));
    if (e.t_s < last_t) bad(fmt::format("t_s must not go back in time ({} after {})", e.t_s, last_t));
    if (e.pool < 0 || e.pool >= site.n_pools)
      bad(fmt::format("pool must be 1..{}, got {}", site.n_pools, e.pool + 1));
    const auto& pl = site.pools[static_cast<std::size_t>(e.pool)];
    if (!std::isfinite(e.level_m) || e.level_m < pl.sensor_min_m || e.level_m > pl.sensor_max_m)
      bad(fmt::format("level_m must lie in the sensor range [{}, {}], got {}", pl.sensor_min_m,
                      pl.sensor_max_m, e.level_m));
    if (!std::isfinite(e.ramp_m_s) || e.ramp_m_s < 0.0 || e.ramp_m_s > max_ramp_m_s)
      bad(fmt::format("ramp_m_s must be in [0, {}], got {}", max_ramp_m_s, e.ramp_m_s));
    last_t = e.t_s;
    out.push_back(e);
  }
  return out;
}

ScheduleRunner::ScheduleRunner(std::vector<ScheduleEntry> entries, loop::ControlLoop& lp,
                               std::function<double()> plant_time_s, std::shared_ptr<spdlog::logger> log)
    : e_(std::move(entries)), lp_(lp), now_(std::move(plant_time_s)), log_(std::move(log)) {}

ScheduleRunner::~ScheduleRunner() {
  stop();
}

void ScheduleRunner::start() {
  if (e_.empty()) return;
  th_ = std::thread([this] {
    std::size_t i = 0;
    while (!stop_ && i < e_.size()) {
      if (now_() >= e_[i].t_s) {
        loop::Command c;
        c.kind = loop::CommandKind::kSetpoint;
        c.index = static_cast<std::int16_t>(e_[i].pool);
        c.value = e_[i].level_m;
        c.ramp_m_s = e_[i].ramp_m_s;
        if (lp_.submit(c))
          log_->info("schedule: pool {} setpoint {:.4f} m at t = {} s", e_[i].pool + 1, e_[i].level_m,
                     e_[i].t_s);
        ++i;
        continue;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
  });
}

void ScheduleRunner::stop() {
  stop_ = true;
  if (th_.joinable()) th_.join();
}

}  // namespace acequia::runtime
