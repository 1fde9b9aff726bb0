#include "acequia/runtime/state_file.hpp"
#include "acequia/control/index.hpp"

#include <fcntl.h>
#include <fmt/format.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "acequia/config/gains_file.hpp"
#include "acequia/config/toml_util.hpp"

namespace acequia::runtime {
namespace {
using acequia::us;
constexpr const char* kSum = "\n[checksum]\n";
}  // namespace

const char* state_load_name(StateLoad s) noexcept {
  switch (s) {
    case StateLoad::kOk:
      return "ok";
    case StateLoad::kMissing:
      return "missing";
    case StateLoad::kTorn:
      return "torn";
    case StateLoad::kMismatch:
      return "mismatched";
    case StateLoad::kStale:
      return "stale";
  }
  return "?";
}

PersistedState state_from_snapshot(const loop::Snapshot& s, const std::string& config_hash,
                                   double now_unix_s) {
  PersistedState st;
  st.config_hash = config_hash;
  st.saved_unix_s = now_unix_s;
  st.n_pools = s.n_pools;
  st.n_gates = s.n_gates;
  st.box_mode = s.box_mode;
  st.box_faults = s.box_faults;
  for (int p = 0; p < s.n_pools; ++p) {
    st.setpoint_m[us(p)] = s.pools[us(p)].target_m;
    st.level_faults[us(p)] = s.pools[us(p)].faults;
    st.disturbance_rate_m_s[us(p)] = s.pools[us(p)].disturbance_rate_m_s;
  }
  for (int g = 0; g < s.n_gates; ++g) {
    st.gate_mode[us(g)] = s.gates[us(g)].mode;
    st.manual_m[us(g)] = s.gates[us(g)].manual_m;
    st.last_opening_m[us(g)] = s.gates[us(g)].position_m;
    st.gate_faults[us(g)] = s.gates[us(g)].faults;
  }
  return st;
}

std::string state_to_text(const PersistedState& st) {
  auto list = [](const auto& a, int n, bool as_int) {
    std::string o = "[";
    for (int i = 0; i < n; ++i) {
      if (i) o += ", ";
      o += as_int ? fmt::format("{}", static_cast<long>(a[us(i)]))
                  : fmt::format("{:.17g}", static_cast<double>(a[us(i)]));
    }
    return o + "]";
  };
  std::array<int, control::kMaxGates> modes{};
  for (int g = 0; g < st.n_gates; ++g) modes[us(g)] = static_cast<int>(st.gate_mode[us(g)]);
  std::string t = "# acequia persisted state; written by the firmware, checksummed: do not edit\n";
  t += fmt::format("version = {}\nconfig_hash = \"{}\"\nsaved_unix_s = {:.17g}\n", kStateVersion,
                   st.config_hash, st.saved_unix_s);
  t += fmt::format("n_pools = {}\nn_gates = {}\nbox_mode = {}\nbox_faults = {}\n", st.n_pools, st.n_gates,
                   static_cast<int>(st.box_mode), st.box_faults);
  t += fmt::format("setpoint_m = {}\nlevel_faults = {}\ndisturbance_rate_m_s = {}\n",
                   list(st.setpoint_m, st.n_pools, false), list(st.level_faults, st.n_pools, true),
                   list(st.disturbance_rate_m_s, st.n_pools, false));
  t += fmt::format("gate_mode = {}\nmanual_m = {}\nlast_opening_m = {}\ngate_faults = {}\n",
                   list(modes, st.n_gates, true), list(st.manual_m, st.n_gates, false),
                   list(st.last_opening_m, st.n_gates, false), list(st.gate_faults, st.n_gates, true));
  t += fmt::format("{}sha256 = \"{}\"\n", kSum + 1, config::sha256_hex(t));
  return t;
}

bool write_state(const std::string& path, const PersistedState& st, std::string* err) {
  const std::string text = state_to_text(st);
  const std::string tmp = path + ".tmp";
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0640);
  if (fd < 0) {
    *err = fmt::format("{}: {}", tmp, std::strerror(errno));
    return false;
  }
  std::size_t off = 0;
  while (off < text.size()) {
    const ssize_t n = ::write(fd, text.data() + off, text.size() - off);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) {
      *err = fmt::format("{}: write: {}", tmp, std::strerror(errno));
      ::close(fd);
      return false;
    }
    off += static_cast<std::size_t>(n);
  }
  if (::fsync(fd) != 0 || ::close(fd) != 0) {
    *err = fmt::format("{}: fsync: {}", tmp, std::strerror(errno));
    return false;
  }
  if (::rename(tmp.c_str(), path.c_str()) != 0) {
    *err = fmt::format("rename {} -> {}: {}", tmp, path, std::strerror(errno));
    return false;
  }
  const std::string dir = config::dir_of(path);
  const int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    ::fsync(dfd);
    ::close(dfd);
  }
  return true;
}

StateLoad read_state(const std::string& path, const std::string& config_hash, double now_unix_s,
                     double max_age_s, PersistedState* out, std::string* why) {
  std::ifstream f(path, std::ios::binary);
  if (!f) {
    *why = "no state file";
    return StateLoad::kMissing;
  }
  std::ostringstream ss;
  ss << f.rdbuf();
  return parse_state(path, ss.str(), config_hash, now_unix_s, max_age_s, out, why);
}

StateLoad parse_state(const std::string& path, const std::string& text, const std::string& config_hash,
                      double now_unix_s, double max_age_s, PersistedState* out, std::string* why) {
  const auto pos = text.rfind(kSum);
  if (pos == std::string::npos) {
    *why = "no checksum (torn write)";
    return StateLoad::kTorn;
  }
  try {
    config::TomlReader r(path, text);
    const toml::table& root = r.root();
    const toml::table& ck = r.table(root, "checksum", "");
    if (r.string(ck, "sha256", "checksum") != config::sha256_hex(text.substr(0, pos + 1))) {
      *why = "checksum does not match";
      return StateLoad::kTorn;
    }
    if (r.integer(root, "version", "") != kStateVersion) {
      *why = "other version";
      return StateLoad::kMismatch;
    }
    PersistedState st;
    st.config_hash = r.string(root, "config_hash", "");
    if (st.config_hash != config_hash) {
      *why = "written for another configuration or gains";
      return StateLoad::kMismatch;
    }
    st.saved_unix_s = r.number(root, "saved_unix_s", "");
    const double age = now_unix_s - st.saved_unix_s;
    if (age > max_age_s || age < -60.0) {
      *why = fmt::format("{:.0f} s old (limit {:.0f} s)", age, max_age_s);
      return StateLoad::kStale;
    }
    st.n_pools = static_cast<int>(r.integer(root, "n_pools", ""));
    st.n_gates = static_cast<int>(r.integer(root, "n_gates", ""));
    if (st.n_pools < 1 || st.n_pools > control::kMaxPools || st.n_gates < 1 ||
        st.n_gates > control::kMaxGates) {
      *why = "dimensions out of range";
      return StateLoad::kMismatch;
    }
    st.box_mode = static_cast<loop::Mode>(r.integer(root, "box_mode", "") & 3);
    st.box_faults = static_cast<std::uint16_t>(r.integer(root, "box_faults", ""));
    const auto sp = r.numbers(root, "setpoint_m", "");
    const auto lf = r.integers(root, "level_faults", "");
    const auto dr = r.numbers(root, "disturbance_rate_m_s", "");
    const auto gm = r.integers(root, "gate_mode", "");
    const auto mm = r.numbers(root, "manual_m", "");
    const auto lo = r.numbers(root, "last_opening_m", "");
    const auto gf = r.integers(root, "gate_faults", "");
    if (static_cast<int>(sp.size()) != st.n_pools || static_cast<int>(lf.size()) != st.n_pools ||
        static_cast<int>(dr.size()) != st.n_pools || static_cast<int>(gm.size()) != st.n_gates ||
        static_cast<int>(mm.size()) != st.n_gates || static_cast<int>(lo.size()) != st.n_gates ||
        static_cast<int>(gf.size()) != st.n_gates) {
      *why = "array sizes do not match";
      return StateLoad::kMismatch;
    }
    for (int p = 0; p < st.n_pools; ++p) {
      st.setpoint_m[us(p)] = sp[us(p)];
      st.level_faults[us(p)] = static_cast<std::uint16_t>(lf[us(p)]);
      st.disturbance_rate_m_s[us(p)] = dr[us(p)];
    }
    for (int g = 0; g < st.n_gates; ++g) {
      st.gate_mode[us(g)] = static_cast<loop::Mode>(gm[us(g)] & 3);
      st.manual_m[us(g)] = mm[us(g)];
      st.last_opening_m[us(g)] = lo[us(g)];
      st.gate_faults[us(g)] = static_cast<std::uint16_t>(gf[us(g)]);
    }
    *out = st;
    *why = fmt::format("{:.0f} s old", age);
    return StateLoad::kOk;
  } catch (const config::ConfigError& e) {
    *why = e.what();
    return StateLoad::kTorn;
  }
}

}  // namespace acequia::runtime
