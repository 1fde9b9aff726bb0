#include "acequia/runtime/schedule.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string_view>
#include <thread>

#include "acequia/formats/strict_number.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::runtime {

std::vector<ScheduleEntry> load_schedule(const std::string& path, const control::PlantModel& site,
                                         double max_ramp_m_s) {
  // Regular files only, at most kMaxScheduleBytes: the text is read whole.
  return parse_schedule(path, formats::read_file(path, kMaxScheduleBytes), site, max_ramp_m_s);
}

std::vector<ScheduleEntry> parse_schedule(const std::string& path, std::string_view text,
                                          const control::PlantModel& site, double max_ramp_m_s) {
  if (text.size() > kMaxScheduleBytes)
    throw formats::ConfigError(
        fmt::format("{}: {} bytes, more than the {} bytes a schedule may have ({} entries)", path,
                    text.size(), kMaxScheduleBytes, kMaxScheduleEntries));
  // Sized once to the file's lines (at most kMaxScheduleEntries): no doubling, memory in proportion.
  std::vector<ScheduleEntry> out;
  out.reserve(std::min<std::size_t>(
      kMaxScheduleEntries, static_cast<std::size_t>(std::count(text.begin(), text.end(), '\n')) + 1));
  int n = 0;
  double last_t = -1.0;
  std::size_t from = 0;
  while (from < text.size()) {
    std::size_t eol = text.find('\n', from);
    if (eol == std::string::npos) eol = text.size();
    std::string_view line(text.data() + from, eol - from);
    from = eol + 1;
    ++n;
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    if (line.empty() || line[0] == '#' || line.rfind("t_s", 0) == 0) continue;
    auto bad = [&](const std::string& what) {
      throw formats::ConfigError(fmt::format("{}:{}: {}", path, n, what));
    };
    std::vector<std::string_view> cells;
    for (std::size_t i = 0;;) {
      const std::size_t c = line.find(',', i);
      std::string_view cell = line.substr(i, c == std::string_view::npos ? std::string_view::npos : c - i);
      while (!cell.empty() && (cell.front() == ' ' || cell.front() == '\t')) cell.remove_prefix(1);
      while (!cell.empty() && (cell.back() == ' ' || cell.back() == '\t')) cell.remove_suffix(1);
      cells.push_back(cell);
      if (c == std::string_view::npos) break;
      i = c + 1;
    }
    if (cells.size() < 3 || cells.size() > 4) bad("expected t_s,pool,level_m[,ramp_m_s]");
    if (out.size() >= kMaxScheduleEntries)
      bad(fmt::format("more than the {} entries a schedule may have", kMaxScheduleEntries));
    ScheduleEntry e;
    long pool = 0;
    if (!formats::parse_real(cells[0], &e.t_s)) bad(fmt::format("t_s must be a number, got '{}'", cells[0]));
    if (!formats::parse_int(cells[1], 1, site.n_pools, &pool))
      bad(fmt::format("pool must be a whole number 1..{}, got '{}'", site.n_pools, cells[1]));
    e.pool = static_cast<int>(pool - 1);
    if (!formats::parse_real(cells[2], &e.level_m))
      bad(fmt::format("level_m must be a number, got '{}'", cells[2]));
    if (cells.size() == 4 && !formats::parse_real(cells[3], &e.ramp_m_s))
      bad(fmt::format("ramp_m_s must be a number, got '{}'", cells[3]));
    if (e.t_s < 0.0) bad(fmt::format("t_s must be >= 0, got {}", e.t_s));
    if (e.t_s < last_t) bad(fmt::format("t_s must not go back in time ({} after {})", e.t_s, last_t));
    const auto& pl = site.pools[static_cast<std::size_t>(e.pool)];
    if (e.level_m < pl.band_min_m() || e.level_m > pl.band_max_m())
      bad(fmt::format(
          "level_m must lie in the sensor range [{}, {}] and in pool {}'s operating band [{}, {}] "
          "(site: level_min_m, level_max_m), got {}",
          pl.sensor_min_m, pl.sensor_max_m, e.pool + 1, pl.band_min_m(), pl.band_max_m(), e.level_m));
    if (e.ramp_m_s < 0.0 || e.ramp_m_s > max_ramp_m_s)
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
  th_.start("acq-schedule", hal::kServiceStackBytes, [this] {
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
