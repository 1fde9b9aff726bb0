#include "acequia/formats/params.hpp"

namespace acequia::formats {
namespace detail {

std::vector<std::string_view> split_choices(std::string_view choices) {
  std::vector<std::string_view> out;
  std::size_t from = 0;
  while (from <= choices.size()) {
    const std::size_t bar = choices.find('|', from);
    const std::size_t end = bar == std::string_view::npos ? choices.size() : bar;
    out.push_back(choices.substr(from, end - from));
    if (bar == std::string_view::npos) break;
    from = bar + 1;
  }
  return out;
}

std::string number_text(double v) {
  return fmt::format("{}", v);
}

std::string range_text(double min, double max, bool min_open, bool integer) {
  const bool lo = std::isfinite(min), hi = std::isfinite(max);
  if (integer && lo && hi) return fmt::format("in {}..{}", number_text(min), number_text(max));
  if (lo && hi) return fmt::format("in {}{}, {}]", min_open ? "(" : "[", number_text(min), number_text(max));
  if (lo) return fmt::format("{} {}", min_open ? ">" : ">=", number_text(min));
  if (hi) return fmt::format("<= {}", number_text(max));
  return "any";
}

bool in_range(double v, double min, double max, bool min_open) {
  if (std::isnan(v)) return false;
  if (min_open ? !(v > min) : !(v >= min)) return false;
  return v <= max;
}

}  // namespace detail

std::string params_markdown(const std::string& title, const std::string& intro,
                            const std::vector<SectionDoc>& sections) {
  auto cell = [](const std::string& s) {
    std::string o;
    for (char c : s) o += c == '|' ? std::string("\\|") : std::string(1, c);
    return o;
  };
  std::string o = title.empty() ? std::string() : "# " + title + "\n\n" + intro + "\n";
  for (const auto& s : sections) {
    o += s.heading.empty() ? fmt::format("\n## `[{}]`\n\n{}\n\n", s.name, s.doc)
                           : fmt::format("\n## {}\n\n{}\n\n", s.heading, s.doc);
    o += "| key | type | default | range | unit | meaning |\n|---|---|---|---|---|---|\n";
    for (const auto& r : s.rows)
      o += fmt::format("| `{}` | {} | `{}` | {} | {} | {} |\n", r.key, cell(r.type), cell(r.def),
                       cell(r.range), cell(r.unit), cell(r.doc));
  }
  return o;
}

}  // namespace acequia::formats
