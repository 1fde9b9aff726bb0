#pragma once
// Strict TOML reading for start-up: every key typed and range-checked, unknown keys refused, and
// every message names the file and the key ("site.toml: pools[2].tau_s must be >= 0, got -1").
#include <cstddef>
#include <functional>
#include <initializer_list>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include <toml++/toml.h>

namespace acequia::formats {

// The one error type of start-up parsing; what() is the whole message for the operator.
class ConfigError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

class TomlReader {
 public:
  // Parses the file; throws ConfigError naming the file, line and column on a syntax error.
  explicit TomlReader(std::string path);
  TomlReader(std::string path, std::string_view text);
  [[nodiscard]] const toml::table& root() const { return root_; }
  [[nodiscard]] const std::string& path() const { return path_; }

  [[noreturn]] void fail(const std::string& key, const std::string& what) const;

  // Table access: `where` is the dotted path used in messages.
  const toml::table& table(const toml::table& t, std::string_view key, const std::string& where) const;
  const toml::table* opt_table(const toml::table& t, std::string_view key, const std::string& where) const;
  const toml::array& array(const toml::table& t, std::string_view key, const std::string& where) const;
  const toml::array* opt_array(const toml::table& t, std::string_view key, const std::string& where) const;
  void allowed(const toml::table& t, std::initializer_list<std::string_view> keys,
               const std::string& where) const;

  double number(const toml::table& t, std::string_view key, const std::string& where) const;
  double number_or(const toml::table& t, std::string_view key, const std::string& where, double def) const;
  long integer(const toml::table& t, std::string_view key, const std::string& where) const;
  long integer_or(const toml::table& t, std::string_view key, const std::string& where, long def) const;
  std::string string(const toml::table& t, std::string_view key, const std::string& where) const;
  std::string string_or(const toml::table& t, std::string_view key, const std::string& where,
                        const std::string& def) const;
  bool boolean_or(const toml::table& t, std::string_view key, const std::string& where, bool def) const;

  // Element access in arrays.
  double number_at(const toml::array& a, std::size_t i, const std::string& where) const;
  long integer_at(const toml::array& a, std::size_t i, const std::string& where) const;
  std::vector<double> numbers(const toml::table& t, std::string_view key, const std::string& where) const;
  std::vector<long> integers(const toml::table& t, std::string_view key, const std::string& where) const;

 private:
  std::string path_;
  toml::table root_;
};

std::string join_key(const std::string& where, std::string_view key);
// Every input file (configuration, site, gains, scenario, schedule, state) is at most this large.
inline constexpr std::size_t kMaxInputFileBytes = 16U << 20;
// A regular file's whole content; throws ConfigError (cannot open, not a regular file, too large).
std::string read_file(const std::string& path, std::size_t max_bytes = kMaxInputFileBytes);
std::string dir_of(const std::string& path);
std::string resolve(const std::string& base_dir, const std::string& p);  // relative to base_dir

}  // namespace acequia::formats
