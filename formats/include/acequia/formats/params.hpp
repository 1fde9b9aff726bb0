#pragma once
// Parameters described once (the model: PX4's parameter metadata, ArduPilot's @Param comments).
// A configuration section is a table of descriptors -- key, type, range, unit, one-line doc --
// each bound to the field of the struct it fills. The default is that field's value in a
// default-constructed struct, so it is written in exactly one place. The same table drives the
// parser (unknown keys, types, ranges, messages naming file and key), `acequia check` (which is
// the parser), and the generated reference `docs/CONFIG.md` (`acequia config-reference`; a test
// fails when the checked-in page is stale). Rules between keys stay code, after the table is read.
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include <fmt/format.h>

#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {

enum class ParamType : std::uint8_t {
  kBool,
  kInt,
  kReal,
  kString,
  kPath,
  kChoice,
  kIntList,
  kStringList,
  kRealList,  // a list of numbers of any length (rules on its length stay code)
  kRealEach,  // one number per pool or per gate (`each`): a list of exactly that many
  kIntEach,   // one integer per pool or per gate
  // A key whose value no descriptor type reads (a sub-table, a list of lists): read_params knows the
  // key and leaves it to the code after it; the reference row shows type_text.
  kReadByCode,
};

// What a kRealEach/kIntEach list has one entry for; read_params is told how many of each.
enum class Each : std::uint8_t { kPool, kGate };
struct Counts {
  int pools = 0, gates = 0;
};

inline constexpr double kNoLimit = std::numeric_limits<double>::infinity();

template <class T>
struct Param {
  std::string_view key{};
  ParamType type = ParamType::kReal;
  std::string_view unit{};                 // "s", "m", "m/s", "bytes", "" (none)
  double min = -kNoLimit, max = kNoLimit;  // numbers, integers and list elements: [min, max]
  bool min_open = false;                   // (min, max]
  std::string_view doc{};
  std::string_view choices{};  // kChoice: the accepted names, "|"-separated, in enum order
  // The field it fills: exactly one of these, by type. kPath is a string resolved against the
  // configuration file's folder; kChoice stores the index of the name among `choices`.
  double& (*real)(T&) = nullptr;
  int& (*int32)(T&) = nullptr;
  long& (*int64)(T&) = nullptr;
  bool& (*boolean)(T&) = nullptr;
  std::string& (*string)(T&) = nullptr;
  std::vector<int>& (*ints)(T&) = nullptr;
  std::vector<std::string>& (*strings)(T&) = nullptr;
  int (*get_choice)(const T&) = nullptr;
  void (*set_choice)(T&, int) = nullptr;
  bool required = false;                        // no default: the key must be given
  std::vector<double>& (*reals)(T&) = nullptr;  // kRealList
  // kRealEach/kIntEach: the first of the struct's per-pool (per-gate) entries, which entry it has
  // one of, and the value every entry takes when the key is absent (NaN: the struct's own).
  double* (*each_real)(T&) = nullptr;
  int* (*each_int)(T&) = nullptr;
  Each each = Each::kPool;
  double each_default = std::numeric_limits<double>::quiet_NaN();
  // A default that depends on the other keys of the section: when the key is absent, fill_default
  // sets it after every given key is read, and the reference page shows default_text. default_text
  // alone documents a default the reader sets before the table is read (say "pool-N").
  void (*fill_default)(T&) = nullptr;
  std::string_view default_text{};
  std::string_view type_text{};  // kReadByCode: the reference page's type column
};

struct SectionDoc {
  std::string name;     // "loop", "hal.sensors", "[gates]"
  std::string heading;  // the page's heading for it (empty: `[name]`)
  std::string doc;
  struct Row {
    std::string key, type, def, range, unit, doc;
  };
  std::vector<Row> rows;
};

namespace detail {
std::vector<std::string_view> split_choices(std::string_view choices);
std::string range_text(double min, double max, bool min_open, bool integer);
std::string number_text(double v);
bool in_range(double v, double min, double max, bool min_open);
}  // namespace detail

namespace detail {
// One given key of a table: its value read, range-checked and stored (read_params' inner step).
template <class T>
void read_param(const TomlReader& r, const toml::table* t, const std::string& where, const std::string& key,
                const Param<T>& p, T* out, const std::string& base_dir, int n_each) {
  const bool integer =
      p.type == ParamType::kInt || p.type == ParamType::kIntList || p.type == ParamType::kIntEach;
  auto check = [&](double v, const std::string& k) {
    if (!detail::in_range(v, p.min, p.max, p.min_open))
      r.fail(k, fmt::format("must be {}{}, got {}", detail::range_text(p.min, p.max, p.min_open, integer),
                            p.unit.empty() ? "" : " " + std::string(p.unit), detail::number_text(v)));
  };
  switch (p.type) {
    case ParamType::kBool:
      p.boolean(*out) = r.boolean_or(*t, p.key, where, false);
      break;
    case ParamType::kInt: {
      const long v = r.integer(*t, p.key, where);
      check(static_cast<double>(v), key);
      if (p.int32 != nullptr)
        p.int32(*out) = static_cast<int>(v);
      else
        p.int64(*out) = v;
      break;
    }
    case ParamType::kReal: {
      const double v = r.number(*t, p.key, where);
      check(v, key);
      p.real(*out) = v;
      break;
    }
    case ParamType::kString:
      p.string(*out) = r.string(*t, p.key, where);
      break;
    case ParamType::kPath: {
      const std::string v = r.string(*t, p.key, where);
      p.string(*out) = v.empty() ? v : resolve(base_dir, v);
      break;
    }
    case ParamType::kChoice: {
      const std::string v = r.string(*t, p.key, where);
      const auto names = detail::split_choices(p.choices);
      int found = -1;
      for (std::size_t i = 0; i < names.size(); ++i)
        if (names[i] == v) found = static_cast<int>(i);
      if (found < 0) {
        std::string list;
        for (std::size_t i = 0; i < names.size(); ++i)
          list += (i == 0 ? "" : i + 1 == names.size() ? " or " : ", ") + std::string(names[i]);
        r.fail(key, fmt::format("must be {}, got '{}'", list, v));
      }
      p.set_choice(*out, found);
      break;
    }
    case ParamType::kIntList: {
      std::vector<int>& dst = p.ints(*out);
      dst.clear();
      const toml::array& a = r.array(*t, p.key, where);
      for (std::size_t i = 0; i < a.size(); ++i) {
        const long v = r.integer_at(a, i, key);
        check(static_cast<double>(v), fmt::format("{}[{}]", key, i));
        dst.push_back(static_cast<int>(v));
      }
      break;
    }
    case ParamType::kStringList: {
      std::vector<std::string>& dst = p.strings(*out);
      dst.clear();
      const toml::array& a = r.array(*t, p.key, where);
      for (std::size_t i = 0; i < a.size(); ++i) {
        const auto* s = a.get(i)->as_string();
        if (s == nullptr) r.fail(fmt::format("{}[{}]", key, i), "must be a string");
        dst.push_back(s->get());
      }
      break;
    }
    case ParamType::kRealList: {
      std::vector<double>& dst = p.reals(*out);
      dst.clear();
      const toml::array& a = r.array(*t, p.key, where);
      for (std::size_t i = 0; i < a.size(); ++i) {
        const double v = r.number_at(a, i, key);
        check(v, fmt::format("{}[{}]", key, i));
        dst.push_back(v);
      }
      break;
    }
    case ParamType::kReadByCode:
      break;
    case ParamType::kRealEach:
    case ParamType::kIntEach: {
      const toml::array& a = r.array(*t, p.key, where);
      if (static_cast<int>(a.size()) != n_each)
        r.fail(key, fmt::format("must have {} entries (one per {}), got {}", n_each,
                                p.each == Each::kPool ? "pool" : "gate", a.size()));
      for (std::size_t i = 0; i < a.size(); ++i) {
        const std::string k = fmt::format("{}[{}]", key, i);
        if (p.type == ParamType::kRealEach) {
          const double v = r.number_at(a, i, key);
          check(v, k);
          p.each_real(*out)[i] = v;
        } else {
          const long v = r.integer_at(a, i, key);
          check(static_cast<double>(v), k);
          p.each_int(*out)[i] = static_cast<int>(v);
        }
      }
      break;
    }
  }
}
}  // namespace detail

// Reads `t` (nullptr: the section is absent, every key keeps its default) into *out. `where` is the
// section's dotted name for messages; `base_dir` resolves kPath values; `counts` sizes the
// per-pool and per-gate lists. Throws ConfigError.
template <class T>
void read_params(const TomlReader& r, const toml::table* t, const std::string& where,
                 std::span<const Param<T>> params, T* out, const std::string& base_dir = ".",
                 Counts counts = {}) {
  if (t != nullptr)
    for (const auto& [k, v] : *t) {
      (void)v;
      bool known = false;
      for (const auto& p : params) known = known || p.key == k.str();
      if (!known) {
        std::string list;
        for (const auto& p : params) list += (list.empty() ? "" : ", ") + std::string(p.key);
        r.fail(join_key(where, k.str()), fmt::format("is not a known key (known here: {})", list));
      }
    }
  for (const auto& p : params) {
    const std::string key = join_key(where, p.key);
    const bool given = t != nullptr && t->contains(p.key);
    const bool each = p.type == ParamType::kRealEach || p.type == ParamType::kIntEach;
    const int n_each = p.each == Each::kPool ? counts.pools : counts.gates;
    if (!given) {
      if (p.required) r.fail(key, "is missing");
      if (each && !std::isnan(p.each_default))
        for (int i = 0; i < n_each; ++i) {
          if (p.each_real != nullptr)
            p.each_real(*out)[i] = p.each_default;
          else
            p.each_int(*out)[i] = static_cast<int>(p.each_default);
        }
      continue;
    }
    detail::read_param(r, t, where, key, p, out, base_dir, n_each);
  }
  // Defaults that depend on the keys just read.
  for (const auto& p : params)
    if (p.fill_default != nullptr && !(t != nullptr && t->contains(p.key))) p.fill_default(*out);
}

// The reference page's view of a table: defaults are read off a default-constructed T.
template <class T>
SectionDoc describe_params(std::string name, std::string doc, std::span<const Param<T>> params,
                           const T& defaults = T{}) {
  SectionDoc d{std::move(name), {}, std::move(doc), {}};
  T def = defaults;
  for (const auto& p : params) {
    SectionDoc::Row row;
    row.key = std::string(p.key);
    row.unit = std::string(p.unit);
    row.doc = std::string(p.doc);
    const bool integer =
        p.type == ParamType::kInt || p.type == ParamType::kIntList || p.type == ParamType::kIntEach;
    const bool ranged = std::isfinite(p.min) || std::isfinite(p.max);
    switch (p.type) {
      case ParamType::kBool:
        row.type = "bool";
        row.def = p.boolean(def) ? "true" : "false";
        break;
      case ParamType::kInt:
        row.type = "integer";
        row.def = p.int32 != nullptr ? std::to_string(p.int32(def)) : std::to_string(p.int64(def));
        break;
      case ParamType::kReal:
        row.type = "number";
        row.def = detail::number_text(p.real(def));
        break;
      case ParamType::kString:
      case ParamType::kPath:
        row.type = p.type == ParamType::kPath ? "path" : "string";
        row.def = "\"" + p.string(def) + "\"";
        break;
      case ParamType::kChoice: {
        row.type = "one of " + std::string(p.choices);
        const auto names = detail::split_choices(p.choices);
        const int i = p.get_choice(def);
        row.def = i >= 0 && static_cast<std::size_t>(i) < names.size()
                      ? "\"" + std::string(names[static_cast<std::size_t>(i)]) + "\""
                      : "?";
        break;
      }
      case ParamType::kIntList:
      case ParamType::kStringList:
      case ParamType::kRealList:
        row.type = p.type == ParamType::kIntList    ? "integer list"
                   : p.type == ParamType::kRealList ? "number list"
                                                    : "string list";
        row.def = "[]";
        break;
      case ParamType::kRealEach:
      case ParamType::kIntEach: {
        row.type = fmt::format("{} per {}", p.type == ParamType::kIntEach ? "integer" : "number",
                               p.each == Each::kPool ? "pool" : "gate");
        const double v = !std::isnan(p.each_default) ? p.each_default
                         : p.each_real != nullptr    ? p.each_real(def)[0]
                                                     : static_cast<double>(p.each_int(def)[0]);
        row.def = detail::number_text(v) + " each";
        break;
      }
      case ParamType::kReadByCode:
        row.type = std::string(p.type_text);
        break;
    }
    if (p.required) row.def = "(required)";
    if (!p.default_text.empty()) row.def = std::string(p.default_text);
    if (ranged) row.range = detail::range_text(p.min, p.max, p.min_open, integer);
    d.rows.push_back(std::move(row));
  }
  return d;
}

// A descriptor table as the span read_params and describe_params take.
template <class T, std::size_t N>
std::span<const Param<T>> params_of(const Param<T> (&table)[N]) {
  return std::span<const Param<T>>(table, N);
}

// Markdown for a list of sections (the generated reference page); an empty title gives the
// sections alone, for a page assembled from several programs' references.
std::string params_markdown(const std::string& title, const std::string& intro,
                            const std::vector<SectionDoc>& sections);

}  // namespace acequia::formats
