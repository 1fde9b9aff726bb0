#include "acequia/formats/toml_util.hpp"

#include <fmt/format.h>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>

namespace acequia::formats {

std::string join_key(const std::string& where, std::string_view key) {
  if (where.empty()) return std::string(key);
  return where + "." + std::string(key);
}

std::string read_file(const std::string& path, std::size_t max_bytes) {
  // O_NONBLOCK: opening a FIFO nobody writes to must not hang the tools; only regular files are
  // read at all (a FIFO, /dev/zero or a directory is refused), and only up to max_bytes.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NOCTTY | O_NONBLOCK);
  if (fd < 0) throw ConfigError(fmt::format("{}: cannot open file ({})", path, std::strerror(errno)));
  struct stat st {};
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    throw ConfigError(
        fmt::format("{}: not a regular file (acequia reads its inputs only from regular files, "
                    "not from FIFOs, devices or directories)",
                    path));
  }
  if (static_cast<std::uint64_t>(st.st_size) > max_bytes) {
    ::close(fd);
    throw ConfigError(fmt::format("{}: {} bytes, more than the {} bytes an input file may have", path,
                                  st.st_size, max_bytes));
  }
  std::string out;
  out.resize(static_cast<std::size_t>(st.st_size));
  std::size_t have = 0;
  while (true) {
    if (have == out.size()) {
      if (out.size() >= max_bytes) break;  // the file grew while being read: stop at the limit
      out.resize(std::min(max_bytes, out.size() + 4096));
    }
    const ssize_t n = ::read(fd, out.data() + have, out.size() - have);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) {
      const int e = errno;
      ::close(fd);
      throw ConfigError(fmt::format("{}: read error ({})", path, std::strerror(e)));
    }
    if (n == 0) break;
    have += static_cast<std::size_t>(n);
  }
  ::close(fd);
  out.resize(have);
  return out;
}

std::string dir_of(const std::string& path) {
  auto d = std::filesystem::path(path).parent_path();
  return d.empty() ? std::string(".") : d.string();
}

std::string resolve(const std::string& base_dir, const std::string& p) {
  std::filesystem::path q(p);
  if (q.is_absolute()) return p;
  return (std::filesystem::path(base_dir) / q).lexically_normal().string();
}

namespace {
toml::table parse_or_throw(const std::string& path, std::string_view text) {
  try {
    return toml::parse(text, path);
  } catch (const toml::parse_error& e) {
    throw ConfigError(fmt::format("{}:{}:{}: TOML syntax error: {}", path, e.source().begin.line,
                                  e.source().begin.column, e.description()));
  }
}
}  // namespace

TomlReader::TomlReader(std::string path) : path_(std::move(path)) {
  const std::string text = read_file(path_);
  root_ = parse_or_throw(path_, text);
}

TomlReader::TomlReader(std::string path, std::string_view text)
    : path_(std::move(path)), root_(parse_or_throw(path_, text)) {}

void TomlReader::fail(const std::string& key, const std::string& what) const {
  throw ConfigError(fmt::format("{}: {} {}", path_, key, what));
}

const toml::table* TomlReader::opt_table(const toml::table& t, std::string_view key,
                                         const std::string& where) const {
  const toml::node* n = t.get(key);
  if (n == nullptr) return nullptr;
  if (!n->is_table()) fail(join_key(where, key), "must be a table");
  return n->as_table();
}

const toml::table& TomlReader::table(const toml::table& t, std::string_view key,
                                     const std::string& where) const {
  const toml::table* r = opt_table(t, key, where);
  if (r == nullptr) fail(join_key(where, key), "is missing (a table is required)");
  return *r;
}

const toml::array* TomlReader::opt_array(const toml::table& t, std::string_view key,
                                         const std::string& where) const {
  const toml::node* n = t.get(key);
  if (n == nullptr) return nullptr;
  if (!n->is_array()) fail(join_key(where, key), "must be an array");
  return n->as_array();
}

const toml::array& TomlReader::array(const toml::table& t, std::string_view key,
                                     const std::string& where) const {
  const toml::array* r = opt_array(t, key, where);
  if (r == nullptr) fail(join_key(where, key), "is missing (an array is required)");
  return *r;
}

void TomlReader::allowed(const toml::table& t, std::initializer_list<std::string_view> keys,
                         const std::string& where) const {
  for (const auto& [k, v] : t) {
    bool ok = false;
    for (auto a : keys) ok = ok || (k.str() == a);
    if (!ok) {
      std::string list;
      for (auto a : keys) list += (list.empty() ? "" : ", ") + std::string(a);
      fail(join_key(where, k.str()), fmt::format("is not a known key (known here: {})", list));
    }
  }
}

namespace {
bool node_number(const toml::node& n, double* out) {
  if (auto f = n.as_floating_point()) {
    *out = f->get();
    return true;
  }
  if (auto i = n.as_integer()) {
    *out = static_cast<double>(i->get());
    return true;
  }
  return false;
}
}  // namespace

double TomlReader::number(const toml::table& t, std::string_view key, const std::string& where) const {
  const toml::node* n = t.get(key);
  if (n == nullptr) fail(join_key(where, key), "is missing (a number is required)");
  double v = 0.0;
  if (!node_number(*n, &v)) fail(join_key(where, key), "must be a number");
  if (!std::isfinite(v)) fail(join_key(where, key), fmt::format("must be finite, got {}", v));
  return v;
}

double TomlReader::number_or(const toml::table& t, std::string_view key, const std::string& where,
                             double def) const {
  return t.contains(key) ? number(t, key, where) : def;
}

long TomlReader::integer(const toml::table& t, std::string_view key, const std::string& where) const {
  const toml::node* n = t.get(key);
  if (n == nullptr) fail(join_key(where, key), "is missing (an integer is required)");
  auto i = n->as_integer();
  if (i == nullptr) fail(join_key(where, key), "must be an integer");
  return static_cast<long>(i->get());
}

long TomlReader::integer_or(const toml::table& t, std::string_view key, const std::string& where,
                            long def) const {
  return t.contains(key) ? integer(t, key, where) : def;
}

std::string TomlReader::string(const toml::table& t, std::string_view key, const std::string& where) const {
  const toml::node* n = t.get(key);
  if (n == nullptr) fail(join_key(where, key), "is missing (a string is required)");
  auto s = n->as_string();
  if (s == nullptr) fail(join_key(where, key), "must be a string");
  return s->get();
}

std::string TomlReader::string_or(const toml::table& t, std::string_view key, const std::string& where,
                                  const std::string& def) const {
  return t.contains(key) ? string(t, key, where) : def;
}

bool TomlReader::boolean_or(const toml::table& t, std::string_view key, const std::string& where,
                            bool def) const {
  const toml::node* n = t.get(key);
  if (n == nullptr) return def;
  auto b = n->as_boolean();
  if (b == nullptr) fail(join_key(where, key), "must be true or false");
  return b->get();
}

double TomlReader::number_at(const toml::array& a, std::size_t i, const std::string& where) const {
  const std::string k = fmt::format("{}[{}]", where, i);
  if (i >= a.size()) fail(k, "is missing");
  double v = 0.0;
  if (!node_number(*a.get(i), &v)) fail(k, "must be a number");
  if (!std::isfinite(v)) fail(k, fmt::format("must be finite, got {}", v));
  return v;
}

long TomlReader::integer_at(const toml::array& a, std::size_t i, const std::string& where) const {
  const std::string k = fmt::format("{}[{}]", where, i);
  if (i >= a.size()) fail(k, "is missing");
  auto n = a.get(i)->as_integer();
  if (n == nullptr) fail(k, "must be an integer");
  return static_cast<long>(n->get());
}

std::vector<double> TomlReader::numbers(const toml::table& t, std::string_view key,
                                        const std::string& where) const {
  const toml::array& a = array(t, key, where);
  std::vector<double> v;
  for (std::size_t i = 0; i < a.size(); ++i) v.push_back(number_at(a, i, join_key(where, key)));
  return v;
}

std::vector<long> TomlReader::integers(const toml::table& t, std::string_view key,
                                       const std::string& where) const {
  const toml::array& a = array(t, key, where);
  std::vector<long> v;
  for (std::size_t i = 0; i < a.size(); ++i) v.push_back(integer_at(a, i, join_key(where, key)));
  return v;
}

}  // namespace acequia::formats
