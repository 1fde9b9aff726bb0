#include "acequia/runtime/state_file.hpp"
#include "acequia/control/index.hpp"

#include <fmt/format.h>
#include <time.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <sstream>

#include "acequia/formats/atomic_file.hpp"
#include "acequia/formats/gains_file.hpp"
#include "acequia/formats/toml_util.hpp"

namespace acequia::runtime {
namespace {
using acequia::us;
constexpr const char* kSum = "\n[checksum]\n";

double clock_s(clockid_t id) noexcept {
  timespec ts{};
  clock_gettime(id, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

std::string wall_text(double unix_s) {
  if (!std::isfinite(unix_s)) return "?";
  const auto t = static_cast<time_t>(unix_s);
  std::tm tm{};
  if (gmtime_r(&t, &tm) == nullptr) return "?";
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}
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
  }
  return "?";
}

std::string this_boot_id() {
  std::ifstream f("/proc/sys/kernel/random/boot_id");
  std::string id;
  std::getline(f, id);
  // A UUID: anything else is not trusted to identify the boot.
  if (id.size() != 36 || id.find_first_not_of("0123456789abcdef-") != std::string::npos) return {};
  return id;
}

double boottime_s() noexcept {
  return clock_s(CLOCK_BOOTTIME);
}

SaveStamp stamp_now(std::uint64_t seq) {
  static const std::string boot = this_boot_id();
  return SaveStamp{seq, boot, boottime_s(), clock_s(CLOCK_REALTIME)};
}

PersistedState state_from_snapshot(const loop::Snapshot& s, const std::string& config_hash,
                                   const SaveStamp& stamp) {
  PersistedState st;
  st.config_hash = config_hash;
  st.seq = stamp.seq;
  st.boot_id = stamp.boot_id;
  st.boot_s = stamp.boot_s;
  st.wall_unix_s = stamp.wall_unix_s;
  st.n_pools = s.n_pools;
  st.n_gates = s.n_gates;
  st.box_mode = s.box_mode;
  st.box_faults = s.box_faults;
  for (int p = 0; p < s.n_pools; ++p) {
    const loop::PoolSnapshot& ps = s.pools[us(p)];
    st.setpoint_m[us(p)] = ps.setpoint_m;
    st.target_m[us(p)] = ps.target_m;
    st.ramp_m_s[us(p)] = ps.setpoint_m != ps.target_m ? ps.ramp_m_s : 0.0;
    st.level_faults[us(p)] = ps.faults;
    st.level_acked[us(p)] = ps.acked;
    st.disturbance_rate_m_s[us(p)] = ps.disturbance_rate_m_s;
  }
  for (int g = 0; g < s.n_gates; ++g) {
    const loop::GateSnapshot& gs = s.gates[us(g)];
    st.gate_mode[us(g)] = gs.mode;
    st.manual_m[us(g)] = gs.manual_m;
    st.last_opening_m[us(g)] = gs.position_m;
    st.gate_faults[us(g)] = gs.faults;
    st.gate_acked[us(g)] = gs.acked;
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
  t += fmt::format("version = {}\nconfig_hash = \"{}\"\nseq = {}\nboot_id = \"{}\"\nboot_s = {:.17g}\n",
                   kStateVersion, st.config_hash, st.seq, st.boot_id, st.boot_s);
  t += fmt::format("wall_unix_s = {:.17g}  # {} (reported only, never used)\n", st.wall_unix_s,
                   wall_text(st.wall_unix_s));
  t += fmt::format("n_pools = {}\nn_gates = {}\nbox_mode = {}\nbox_faults = {}\n", st.n_pools, st.n_gates,
                   static_cast<int>(st.box_mode), st.box_faults);
  t += fmt::format("setpoint_m = {}\ntarget_m = {}\nramp_m_s = {}\n", list(st.setpoint_m, st.n_pools, false),
                   list(st.target_m, st.n_pools, false), list(st.ramp_m_s, st.n_pools, false));
  t += fmt::format("level_faults = {}\nlevel_acked = {}\ndisturbance_rate_m_s = {}\n",
                   list(st.level_faults, st.n_pools, true), list(st.level_acked, st.n_pools, true),
                   list(st.disturbance_rate_m_s, st.n_pools, false));
  t += fmt::format("gate_mode = {}\nmanual_m = {}\nlast_opening_m = {}\ngate_faults = {}\ngate_acked = {}\n",
                   list(modes, st.n_gates, true), list(st.manual_m, st.n_gates, false),
                   list(st.last_opening_m, st.n_gates, false), list(st.gate_faults, st.n_gates, true),
                   list(st.gate_acked, st.n_gates, true));
  t += fmt::format("{}sha256 = \"{}\"\n", kSum + 1, formats::sha256_hex(t));
  return t;
}

bool write_state(const std::string& path, const PersistedState& st, std::string* err) {
  return formats::write_file_atomic(path, state_to_text(st), err, 0640);
}

StateLoad read_state(const std::string& path, const std::string& config_hash, PersistedState* out,
                     std::string* why) {
  std::ifstream f(path, std::ios::binary);
  if (!f) {
    *why = "no state file";
    return StateLoad::kMissing;
  }
  std::ostringstream ss;
  ss << f.rdbuf();
  return parse_state(path, ss.str(), config_hash, out, why);
}

StateLoad parse_state(const std::string& path, const std::string& text, const std::string& config_hash,
                      PersistedState* out, std::string* why) {
  const auto pos = text.rfind(kSum);
  if (pos == std::string::npos) {
    *why = "no checksum (torn write)";
    return StateLoad::kTorn;
  }
  try {
    formats::TomlReader r(path, text);
    const toml::table& root = r.root();
    const toml::table& ck = r.table(root, "checksum", "");
    if (r.string(ck, "sha256", "checksum") != formats::sha256_hex(text.substr(0, pos + 1))) {
      *why = "checksum does not match";
      return StateLoad::kTorn;
    }
    PersistedState st;
    st.version = static_cast<int>(r.integer(root, "version", ""));
    if (st.version != kStateVersion && st.version != 1) {
      *why = fmt::format("version {} (this firmware reads 1 and {})", st.version, kStateVersion);
      return StateLoad::kMismatch;
    }
    st.config_hash = r.string(root, "config_hash", "");
    if (st.config_hash != config_hash) {
      *why = "written for another configuration or gains";
      return StateLoad::kMismatch;
    }
    const bool v2 = st.version == kStateVersion;
    if (v2) {
      const long seq = r.integer(root, "seq", "");
      if (seq < 0) {
        *why = "seq is negative";
        return StateLoad::kTorn;
      }
      st.seq = static_cast<std::uint64_t>(seq);
      st.boot_id = r.string(root, "boot_id", "");
      st.boot_s = r.number(root, "boot_s", "");
      st.wall_unix_s = r.number(root, "wall_unix_s", "");
    } else {
      st.wall_unix_s = r.number(root, "saved_unix_s", "");  // the old file's only clock: reported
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
    const auto tg = v2 ? r.numbers(root, "target_m", "") : sp;
    const auto rp = v2 ? r.numbers(root, "ramp_m_s", "") : std::vector<double>(sp.size(), 0.0);
    const auto la = v2 ? r.integers(root, "level_acked", "") : std::vector<long>(lf.size(), 0);
    const auto ga = v2 ? r.integers(root, "gate_acked", "") : std::vector<long>(gf.size(), 0);
    const auto np = static_cast<std::size_t>(st.n_pools), ng = static_cast<std::size_t>(st.n_gates);
    if (sp.size() != np || lf.size() != np || dr.size() != np || tg.size() != np || rp.size() != np ||
        la.size() != np || gm.size() != ng || mm.size() != ng || lo.size() != ng || gf.size() != ng ||
        ga.size() != ng) {
      *why = "array sizes do not match";
      return StateLoad::kMismatch;
    }
    for (int p = 0; p < st.n_pools; ++p) {
      st.setpoint_m[us(p)] = sp[us(p)];
      st.target_m[us(p)] = tg[us(p)];
      st.ramp_m_s[us(p)] = rp[us(p)];
      st.level_faults[us(p)] = static_cast<std::uint16_t>(lf[us(p)]);
      st.level_acked[us(p)] = la[us(p)] != 0;
      st.disturbance_rate_m_s[us(p)] = dr[us(p)];
    }
    for (int g = 0; g < st.n_gates; ++g) {
      st.gate_mode[us(g)] = static_cast<loop::Mode>(gm[us(g)] & 3);
      st.manual_m[us(g)] = mm[us(g)];
      st.last_opening_m[us(g)] = lo[us(g)];
      st.gate_faults[us(g)] = static_cast<std::uint16_t>(gf[us(g)]);
      st.gate_acked[us(g)] = ga[us(g)] != 0;
    }
    *out = st;
    *why = v2 ? fmt::format("save #{}", st.seq) : std::string("version 1");
    return StateLoad::kOk;
  } catch (const formats::ConfigError& e) {
    *why = e.what();
    return StateLoad::kTorn;
  }
}

StateAge judge_age(const PersistedState& st, const SaveStamp& now, double max_age_s) {
  StateAge a;
  a.same_boot = !st.boot_id.empty() && st.boot_id == now.boot_id && st.boot_s <= now.boot_s;
  const std::string walls = fmt::format("the wall clock read {} then and reads {} now (reported only)",
                                        wall_text(st.wall_unix_s), wall_text(now.wall_unix_s));
  if (a.same_boot) {
    a.age_s = now.boot_s - st.boot_s;
    a.recent = a.age_s <= max_age_s;
    a.note = fmt::format("saved {:.0f} s ago in this boot; {}", a.age_s, walls);
  } else {
    a.note = fmt::format("saved before this boot (its age is not known without trusting the wall clock); {}",
                         walls);
  }
  return a;
}

}  // namespace acequia::runtime
