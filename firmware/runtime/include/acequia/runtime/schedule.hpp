#pragma once
// Setpoint schedules: a CSV time series `t_s,pool,level_m[,ramp_m_s]` (plant seconds from start-up,
// pool numbered from 1, absolute level). Validated whole at start-up; a thread hands each entry to
// the loop as an operator command when its time comes (so the loop validates it once more).
#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "acequia/control/model.hpp"
#include "acequia/hal/thread.hpp"
#include "acequia/loop/control_loop.hpp"

namespace spdlog {
class logger;
}

namespace acequia::runtime {

// A schedule has at most this many entries and its file at most this many bytes (refused naming the
// file, and by the box configuration the key loop.schedule): a setpoint change every 15 min on every
// pool of an 8-pool canal for 2 weeks is 10 752 entries; 20 000 of them take 0.6 MB, the file's text
// (1 MiB at most, read whole) about as much again, and with mlockall all of it stays resident.
inline constexpr std::size_t kMaxScheduleEntries = 20000;
inline constexpr std::size_t kMaxScheduleBytes = 1U << 20;

struct ScheduleEntry {
  double t_s = 0.0;
  int pool = 0;  // 0-based
  double level_m = 0.0, ramp_m_s = 0.0;
};

// Throws formats::ConfigError naming the file and the line.
std::vector<ScheduleEntry> load_schedule(const std::string& path, const control::PlantModel& site,
                                         double max_ramp_m_s);
// The same from text already read (`path` names it in messages): tests and the fuzzer.
std::vector<ScheduleEntry> parse_schedule(const std::string& path, std::string_view text,
                                          const control::PlantModel& site, double max_ramp_m_s);

class ScheduleRunner {
 public:
  ScheduleRunner(std::vector<ScheduleEntry> entries, loop::ControlLoop& lp,
                 std::function<double()> plant_time_s, std::shared_ptr<spdlog::logger> log);
  ~ScheduleRunner();
  void start();
  void stop();

 private:
  std::vector<ScheduleEntry> e_;
  loop::ControlLoop& lp_;
  std::function<double()> now_;
  std::shared_ptr<spdlog::logger> log_;
  std::atomic<bool> stop_{false};
  hal::Thread th_;
};

}  // namespace acequia::runtime
