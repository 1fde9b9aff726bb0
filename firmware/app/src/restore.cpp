#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <stdlib.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <string>

#include "acequia/app/application.hpp"
#include "acequia/control/index.hpp"
#include "acequia/runtime/state_file.hpp"
#include "acequia/runtime/status_text.hpp"

namespace acequia::app {
using acequia::us;

// Persisted state: used if whole and written for this configuration, whatever its age (a latched
// fault never expires, and the wall clock is never trusted to judge an age); the disturbance
// estimates only if the state is recent on this boot's own clock. The measurements already won
// (levels and openings come from the devices, never from the file). Applied before the first
// snapshot is published, so nothing ever shows (or saves) the defaults in between. Returns the
// loaded save's number (0: none).
std::uint64_t restore_state(const runtime::Loaded& L, loop::ControlLoop& lp, spdlog::logger& log) {
  runtime::PersistedState st;
  std::string why;
  const std::string sp = (std::filesystem::path(L.cfg.state_dir) / "state.toml").string();
  const auto r = runtime::read_state(sp, L.config_hash, &st, &why);
  if (r == runtime::StateLoad::kOk && (st.n_pools != L.site.n_pools || st.n_gates != L.site.n_gates)) {
    why = "written for another number of pools or gates";
  } else if (r == runtime::StateLoad::kOk) {
    const runtime::StateAge age = runtime::judge_age(st, runtime::stamp_now(0), L.cfg.state_max_age_s);
    std::string faults;
    for (int p = 0; p < st.n_pools; ++p)
      if (st.level_faults[us(p)] != 0)
        faults += fmt::format("{}pool {} {}", faults.empty() ? "" : ", ", p + 1,
                              runtime::level_faults_text(st.level_faults[us(p)]));
    for (int g = 0; g < st.n_gates; ++g)
      if (st.gate_faults[us(g)] != 0)
        faults += fmt::format("{}gate {} {}", faults.empty() ? "" : ", ", g + 1,
                              runtime::gate_faults_text(st.gate_faults[us(g)]));
    if (st.box_faults != 0) faults += fmt::format("{}box", faults.empty() ? "" : ", ");
    log.info("state {}: restored ({}; {}): setpoints, modes{}; latched faults: {}", sp, why, age.note,
             age.recent ? ", disturbance estimates" : "", faults.empty() ? "none" : faults);
    if (!age.recent)
      log.info(
          "state {}: the disturbance estimates are not used (the state is not known to be recent on this "
          "boot's clock); the observers start from zero",
          sp);
    for (int p = 0; p < st.n_pools; ++p) {
      loop::Command c;
      c.kind = loop::CommandKind::kSetpoint;
      c.index = static_cast<std::int16_t>(p);
      c.value = st.setpoint_m[us(p)];
      if (lp.apply_now(c) != loop::CommandError::kOk)
        log.warn("state {}: pool {} setpoint {} m not restored (outside what this site allows)", sp, p + 1,
                 c.value);
      if (st.ramp_m_s[us(p)] > 0.0 && st.target_m[us(p)] != st.setpoint_m[us(p)]) {
        c.value = st.target_m[us(p)];
        c.ramp_m_s = st.ramp_m_s[us(p)];
        (void)lp.apply_now(c);  // the ramp in progress goes on from where it was
      }
    }
    if (st.box_mode != L.cfg.loop.initial_mode) {
      loop::Command c;
      c.kind = loop::CommandKind::kBoxMode;
      c.mode = st.box_mode;
      (void)lp.apply_now(c);
    }
    for (int g = 0; g < st.n_gates; ++g) {
      loop::Command c;
      c.kind = st.gate_mode[us(g)] == loop::Mode::kManual ? loop::CommandKind::kManualOpening
                                                          : loop::CommandKind::kMode;
      c.index = static_cast<std::int16_t>(g);
      c.mode = st.gate_mode[us(g)];
      c.value = st.manual_m[us(g)];
      if (lp.apply_now(c) != loop::CommandError::kOk)
        log.warn("state {}: gate {} manual opening {} m not restored (outside the travel)", sp, g + 1,
                 c.value);
    }
    std::uint32_t la = 0, ga = 0;
    for (int p = 0; p < st.n_pools; ++p)
      if (st.level_acked[us(p)]) la |= 1U << p;
    for (int g = 0; g < st.n_gates; ++g)
      if (st.gate_acked[us(g)]) ga |= 1U << g;
    lp.restore_faults(st.level_faults.data(), st.gate_faults.data(), st.box_faults, la, ga);
    if (age.recent) lp.restore_disturbance(st.disturbance_rate_m_s.data());
    return st.seq;
  }
  if (r == runtime::StateLoad::kMissing) {
    log.info("state {}: none yet; starting from the configuration", sp);
    return 0;
  }
  // Unusable: kept aside for whoever wants to know why (the next save replaces state.toml).
  std::error_code ec;
  std::filesystem::copy_file(sp, sp + ".unused", std::filesystem::copy_options::overwrite_existing, ec);
  log.warn("state {}: not used ({}: {}); starting from the configuration (the file is kept as {}.unused)", sp,
           runtime::state_load_name(r), why, sp);
  return 0;
}

// A directory the controller must write (logs, state): it exists and takes a new file, or it can
// be created. Checked by `check` and before `run` starts anything. Empty: fine; else why not.
std::string unwritable_dir(const std::string& dir) {
  std::filesystem::path p(dir);
  std::error_code ec;
  while (!p.empty() && !std::filesystem::exists(p, ec)) p = p.parent_path();
  if (p.empty()) p = ".";
  if (!std::filesystem::is_directory(p, ec)) return fmt::format("{} is not a directory", p.string());
  std::string tmpl = (p / ".acequia-write-test-XXXXXX").string();
  const int fd = ::mkstemp(tmpl.data());
  if (fd < 0) return fmt::format("cannot create a file in {}: {}", p.string(), std::strerror(errno));
  ::close(fd);
  ::unlink(tmpl.c_str());
  return {};
}

}  // namespace acequia::app
