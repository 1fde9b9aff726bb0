#pragma once
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include "acequia/control/model.hpp"

namespace acequia::test {

inline std::string site_path() {
  return std::string(ACEQUIA_SITE_DIR) + "/site.toml";
}
inline std::string site_file(const std::string& name) {
  return std::string(ACEQUIA_SITE_DIR) + "/" + name;
}

// A CSV with a header row of names and numeric rows.
struct Csv {
  std::vector<std::string> names;
  std::vector<std::vector<double>> rows;
  int col(const std::string& n) const {
    for (std::size_t i = 0; i < names.size(); ++i)
      if (names[i] == n) return static_cast<int>(i);
    return -1;
  }
};
inline Csv read_csv(const std::string& path) {
  Csv c;
  std::ifstream f(path);
  std::string line;
  std::getline(f, line);
  std::stringstream hs(line);
  for (std::string cell; std::getline(hs, cell, ',');) c.names.push_back(cell);
  while (std::getline(f, line)) {
    if (line.empty()) continue;
    std::stringstream ls(line);
    std::vector<double> r;
    for (std::string cell; std::getline(ls, cell, ',');) r.push_back(std::stod(cell));
    c.rows.push_back(r);
  }
  return c;
}

// A one-pool, one-gate plant holding a single element (for element-wise checks).
inline control::PlantModel single(const control::Element& e) {
  control::PlantModel m;
  m.site_name = "single";
  m.n_pools = 1;
  m.n_gates = 1;
  m.pools[0].n_elements = 1;
  m.pools[0].elements[0] = e;
  m.pools[0].elements[0].gate = 0;
  m.pools[0].sensor_max_m = 10;
  m.gates[0].max_opening_m = 10;
  m.gates[0].max_rate_m_s = 1;
  return m;
}

}  // namespace acequia::test
