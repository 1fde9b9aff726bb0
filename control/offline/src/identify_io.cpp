// The files of acequia-identify: the step-test trace it reads (acequia-sim's CSV) and the site file
// it writes for the identified model.
#include <fmt/format.h>

#include <algorithm>
#include <charconv>
#include <cstdlib>
#include <fstream>
#include <istream>
#include <sstream>
#include <string>
#include <system_error>
#include <vector>

#include "acequia/offline/identify.hpp"
#include "identify_internal.hpp"

namespace acequia::control {
namespace {

using identify_detail::element_label;
using identify_detail::join;
using identify_detail::kNaN;

std::string toml_double(double v) {
  std::string s = fmt::format("{}", v);
  if (s.find_first_of(".eEn") == std::string::npos) s += ".0";
  return s;
}
std::string toml_string(const std::string& s) {
  std::string o = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\')
      o += std::string("\\") + c;
    else if (static_cast<unsigned char>(c) < 0x20)
      o += fmt::format("\\u{:04x}", static_cast<unsigned>(c));
    else
      o += c;
  }
  return o + "\"";
}
std::string element_toml(const Element& e, bool with_gate) {
  std::string s = "{ ";
  if (with_gate) s += fmt::format("gate = {}, ", e.gate + 1);
  if (e.b0 != 0.0 || with_gate) s += fmt::format("b0 = {}, ", toml_double(e.b0));
  s += fmt::format("b1 = {}, a = {}, tau_s = {} }}", toml_double(e.b1), toml_double(e.a),
                   toml_double(e.tau_s));
  return s;
}

}  // namespace

// ---- the trace file ----

StepRecord parse_trace_csv(std::istream& in, const std::string& source, const PlantModel& site,
                           const std::string& controller) {
  auto split = [](const std::string& line) {
    std::vector<std::string> cells;
    std::string cell;
    std::stringstream ss(line);
    while (std::getline(ss, cell, ',')) cells.push_back(cell);
    if (!line.empty() && line.back() == ',') cells.emplace_back();
    return cells;
  };
  auto strip_cr = [](std::string& s) {
    if (!s.empty() && s.back() == '\r') s.pop_back();
  };
  std::string line;
  if (!std::getline(in, line)) throw TraceError(fmt::format("{}: empty file (no header)", source));
  strip_cr(line);
  const std::vector<std::string> head = split(line);
  if (head.size() < 2 || head[0] != "controller" || head[1] != "t_s")
    throw TraceError(
        fmt::format("{}: the header must start with 'controller,t_s' (acequia-sim's trace format), got '{}'",
                    source, line.substr(0, 80)));
  // Column numbers of "h{p}_m" and "u{g}_pos_m"; a number beyond the site is a mismatch.
  auto numbered = [](const std::string& s, const std::string& pre, const std::string& post) -> long {
    if (s.size() <= pre.size() + post.size() || s.compare(0, pre.size(), pre) != 0 ||
        s.compare(s.size() - post.size(), post.size(), post) != 0)
      return -1;
    const std::string mid = s.substr(pre.size(), s.size() - pre.size() - post.size());
    if (mid.empty() || mid.find_first_not_of("0123456789") != std::string::npos) return -1;
    long v = -1;
    const auto r = std::from_chars(mid.data(), mid.data() + mid.size(), v);
    return r.ec == std::errc() ? v : -1;
  };
  const int np = site.n_pools, ng = site.n_gates;
  std::vector<long> hcol(us(np), -1), ucol(us(ng), -1);
  std::vector<std::string> problems;
  for (std::size_t c = 2; c < head.size(); ++c) {
    if (const long p = numbered(head[c], "h", "_m"); p >= 1) {
      if (p > np)
        problems.push_back(fmt::format("column {} is the level of pool {}, but the site '{}' has {} pools",
                                       head[c], p, site.site_name, np));
      else
        hcol[us(p - 1)] = static_cast<long>(c);
    }
    if (const long g = numbered(head[c], "u", "_pos_m"); g >= 1) {
      if (g > ng)
        problems.push_back(fmt::format("column {} is the opening of gate {}, but the site '{}' has {} gates",
                                       head[c], g, site.site_name, ng));
      else
        ucol[us(g - 1)] = static_cast<long>(c);
    }
  }
  for (int p = 0; p < np; ++p)
    if (hcol[us(p)] < 0)
      problems.push_back(
          fmt::format("no column h{}_m (the level of pool {} '{}')", p + 1, p + 1, site.pools[us(p)].name));
  for (int g = 0; g < ng; ++g)
    if (ucol[us(g)] < 0)
      problems.push_back(fmt::format("no column u{}_pos_m (the opening of gate {} '{}')", g + 1, g + 1,
                                     site.gates[us(g)].name));
  if (!problems.empty())
    throw TraceError(fmt::format("{}: the trace does not match the site '{}':\n  - {}", source,
                                 site.site_name, join(problems, "\n  - ")));

  StepRecord r;
  r.source = source;
  r.controller = controller;
  r.level_m.assign(us(np), {});
  r.opening_m.assign(us(ng), {});
  for (int p = 0; p < np; ++p) r.level_names.push_back(head[us(hcol[us(p)])]);
  for (int g = 0; g < ng; ++g) r.opening_names.push_back(head[us(ucol[us(g)])]);
  std::vector<std::string> seen;
  long lineno = 1;
  auto number = [&](const std::string& cell, const std::string& col) {
    if (cell.empty()) return kNaN;  // a missing value: refused as NaN if it lies in the window
    char* end = nullptr;
    const double v = std::strtod(cell.c_str(), &end);
    if (end == cell.c_str() || *end != '\0')
      throw TraceError(fmt::format("{} line {}, column {}: '{}' is not a number", source, lineno, col, cell));
    return v;
  };
  while (std::getline(in, line)) {
    ++lineno;
    strip_cr(line);
    if (line.empty()) continue;
    const std::vector<std::string> cells = split(line);
    if (cells.size() != head.size())
      throw TraceError(
          fmt::format("{} line {}: {} cells, the header has {}", source, lineno, cells.size(), head.size()));
    if (std::find(seen.begin(), seen.end(), cells[0]) == seen.end()) seen.push_back(cells[0]);
    if (r.controller.empty()) r.controller = cells[0];
    if (cells[0] != r.controller) continue;
    r.t_s.push_back(number(cells[1], "t_s"));
    for (int p = 0; p < np; ++p)
      r.level_m[us(p)].push_back(number(cells[us(hcol[us(p)])], head[us(hcol[us(p)])]));
    for (int g = 0; g < ng; ++g)
      r.opening_m[us(g)].push_back(number(cells[us(ucol[us(g)])], head[us(ucol[us(g)])]));
    r.line.push_back(lineno);
  }
  if (seen.empty()) throw TraceError(fmt::format("{}: no data rows", source));
  if (r.t_s.empty())
    throw TraceError(fmt::format("{}: no rows for controller '{}' (the trace has: {})", source, r.controller,
                                 join(seen, ", ")));
  return r;
}

StepRecord read_trace_csv(const std::string& path, const PlantModel& site, const std::string& controller) {
  std::ifstream f(path);
  if (!f) throw TraceError(fmt::format("{}: cannot open file", path));
  return parse_trace_csv(f, path, site, controller);
}

// ---- the site file ----

std::string site_toml(const PlantModel& m, const std::string& description, const std::string& header) {
  std::string s;
  std::stringstream hs(header);
  for (std::string l; std::getline(hs, l);) s += l.empty() ? "#\n" : "# " + l + "\n";
  s += fmt::format("\n[site]\nname = {}\ndescription = {}\n", toml_string(m.site_name),
                   toml_string(description));
  for (int g = 0; g < m.n_gates; ++g) {
    const Gate& gt = m.gates[us(g)];
    s += fmt::format(
        "\n[[gates]]\nname = {}\nopening_op_m = {}\nmin_opening_m = {}\nmax_opening_m = {}\nmax_rate_m_s = "
        "{}\n",
        toml_string(gt.name), toml_double(gt.opening_op_m), toml_double(gt.min_opening_m),
        toml_double(gt.max_opening_m), toml_double(gt.max_rate_m_s));
  }
  for (int p = 0; p < m.n_pools; ++p) {
    const Pool& pl = m.pools[us(p)];
    s += fmt::format("\n[[pools]]\nname = {}\nlevel_op_m = {}\nsensor_min_m = {}\nsensor_max_m = {}\n",
                     toml_string(pl.name), toml_double(pl.level_op_m), toml_double(pl.sensor_min_m),
                     toml_double(pl.sensor_max_m));
    // The sensor as the site declares it: the supervision's allowances and a noise-designed observer
    // follow it, so a site deployed from this file must not lose it (0, undeclared, is left out).
    if (pl.sensor_noise_std_m != 0.0)
      s += fmt::format("sensor_noise_std_m = {}\n", toml_double(pl.sensor_noise_std_m));
    if (pl.sensor_quantum_m != 0.0)
      s += fmt::format("sensor_quantum_m = {}\n", toml_double(pl.sensor_quantum_m));
    s += "elements = [\n";
    for (int i = 0; i < pl.n_elements; ++i) {
      const Element& e = pl.elements[us(i)];
      s += fmt::format("  {},  # {} = {}\n", element_toml(e, true),
                       element_label(p, pl.elements, us(i), [](const Element& x) { return x.gate; }),
                       transfer_function_text(e));
    }
    s += "]\n";
    if (pl.has_offtake) s += fmt::format("offtake = {}\n", element_toml(pl.offtake, false));
  }
  return s;
}

}  // namespace acequia::control
