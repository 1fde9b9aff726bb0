#include "acequia/formats/device_profile_file.hpp"

#include <fmt/format.h>

#include <span>

#include "acequia/formats/toml_util.hpp"

namespace acequia::formats {
namespace {
using hal::GateProfile;
using hal::RegField;
using hal::SensorProfile;

// One register field: [level], [status], [target], ... of profile type T.
template <class T, RegField T::*F>
std::vector<Param<T>> reg_params(const char* what) {
  using P = Param<T>;
  return {
      P{.key = "table",
        .type = ParamType::kChoice,
        .doc = "input (FC 4) or holding (FC 3; written fields: holding only)",
        .choices = "input|holding",
        .get_choice = [](const T& p) { return static_cast<int>((p.*F).table); },
        .set_choice = [](T& p, int i) { (p.*F).table = static_cast<hal::RegTable>(i); }},
      P{.key = "address",
        .type = ParamType::kInt,
        .min = 0,
        .max = 65535,
        .doc = what,
        .int32 = [](T& p) -> int& { return (p.*F).address; }},
      P{.key = "type",
        .type = ParamType::kChoice,
        .doc = "register type (32-bit types take two registers)",
        .choices = "float32|int32|uint32|int16|uint16",
        .get_choice = [](const T& p) { return static_cast<int>((p.*F).type); },
        .set_choice = [](T& p, int i) { (p.*F).type = static_cast<hal::RegType>(i); }},
      P{.key = "word_order",
        .type = ParamType::kChoice,
        .doc = "32-bit values: link (the link's word_order), high-first or low-first",
        .choices = "link|high-first|low-first",
        .get_choice = [](const T& p) { return static_cast<int>((p.*F).order); },
        .set_choice = [](T& p, int i) { (p.*F).order = static_cast<hal::FieldOrder>(i); }},
      P{.key = "scale",
        .type = ParamType::kReal,
        .doc = "metres (or counts) = raw x scale + offset",
        .real = [](T& p) -> double& { return (p.*F).scale; }},
      P{.key = "offset",
        .type = ParamType::kReal,
        .unit = "m",
        .doc = "added after scaling",
        .real = [](T& p) -> double& { return (p.*F).offset; }},
  };
}

template <class T>
std::vector<Param<T>> with(std::vector<Param<T>> v, std::initializer_list<Param<T>> more) {
  v.insert(v.end(), more.begin(), more.end());
  return v;
}

using SP = Param<SensorProfile>;
using GP = Param<GateProfile>;

std::vector<SP> sensor_status_params() {
  return with(reg_params<SensorProfile, &SensorProfile::status>("the status word's register"),
              {SP{.key = "fault_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "set: the sensor reports a fault",
                  .int32 = [](SensorProfile& p) -> int& { return p.fault_bit; }},
               SP{.key = "out_of_range_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "set: the reading is outside the sensor's range",
                  .int32 = [](SensorProfile& p) -> int& { return p.out_of_range_bit; }}});
}
std::vector<GP> gate_control_params() {
  return with(reg_params<GateProfile, &GateProfile::control>("the control word's register (holding)"),
              {GP{.key = "enable_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "set: move towards the target",
                  .int32 = [](GateProfile& p) -> int& { return p.enable_bit; }},
               GP{.key = "halt_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "set: stop where it stands",
                  .int32 = [](GateProfile& p) -> int& { return p.halt_bit; }},
               GP{.key = "fault_reset_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "a rising edge clears the drive's fault (sent on re-arm)",
                  .int32 = [](GateProfile& p) -> int& { return p.fault_reset_bit; }}});
}
std::vector<GP> gate_status_params() {
  return with(reg_params<GateProfile, &GateProfile::status>("the status word's register"),
              {GP{.key = "moving_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "the motor is running",
                  .int32 = [](GateProfile& p) -> int& { return p.moving_bit; }},
               GP{.key = "reached_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "at the target",
                  .int32 = [](GateProfile& p) -> int& { return p.reached_bit; }},
               GP{.key = "fault_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "the drive reports a fault",
                  .int32 = [](GateProfile& p) -> int& { return p.fault_bit; }},
               GP{.key = "local_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "in local/manual at the actuator: not ours to command",
                  .int32 = [](GateProfile& p) -> int& { return p.local_bit; }},
               GP{.key = "open_limit_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "on its open limit",
                  .int32 = [](GateProfile& p) -> int& { return p.open_limit_bit; }},
               GP{.key = "closed_limit_bit",
                  .type = ParamType::kInt,
                  .min = -1,
                  .max = 15,
                  .doc = "on its closed limit",
                  .int32 = [](GateProfile& p) -> int& { return p.closed_limit_bit; }}});
}

struct Header {
  std::string name, kind, description;
};
const Param<Header> kHeader[] = {
    {.key = "name",
     .type = ParamType::kString,
     .doc = "the profile's name (logs, diagnostics)",
     .string = [](Header& h) -> std::string& { return h.name; },
     .required = true},
    {.key = "kind",
     .type = ParamType::kString,
     .doc = "level-sensor or gate-actuator",
     .string = [](Header& h) -> std::string& { return h.kind; },
     .required = true},
    {.key = "description",
     .type = ParamType::kString,
     .doc = "the device model, its manual",
     .string = [](Header& h) -> std::string& { return h.description; }},
};

template <class T>
void section(const TomlReader& r, const char* name, const std::vector<Param<T>>& ps, T* out, bool optional,
             bool* present) {
  const toml::table* t = r.opt_table(r.root(), name, "");
  if (t == nullptr && !optional) r.fail(name, "is missing (a table is required)");
  if (present != nullptr) *present = t != nullptr;
  read_params(r, t, name, std::span<const Param<T>>(ps), out);
}

void header(const TomlReader& r, const char* kind, std::string* name) {
  Header h;
  read_params(r, &r.table(r.root(), "profile", ""), "profile", std::span<const Param<Header>>(kHeader), &h);
  if (h.kind != kind) r.fail("profile.kind", fmt::format("must be \"{}\" here, got '{}'", kind, h.kind));
  *name = h.name;
}
}  // namespace

hal::SensorProfile parse_sensor_profile(const std::string& path, const std::string& text) {
  TomlReader r(path, text);
  SensorProfile p;
  header(r, "level-sensor", &p.name);
  r.allowed(r.root(), {"profile", "level", "status", "counter"}, "");
  section(r, "level", reg_params<SensorProfile, &SensorProfile::level>("the level's first register"), &p,
          false, nullptr);
  section(r, "status", sensor_status_params(), &p, true, &p.status.present);
  section(r, "counter",
          reg_params<SensorProfile, &SensorProfile::counter>("the measurement counter's register"), &p, true,
          &p.counter.present);
  if (const std::string why = hal::check_profile(p); !why.empty()) r.fail("profile", why);
  return p;
}

hal::GateProfile parse_gate_profile(const std::string& path, const std::string& text) {
  TomlReader r(path, text);
  GateProfile p;
  header(r, "gate-actuator", &p.name);
  r.allowed(r.root(), {"profile", "target", "control", "position", "status", "echo"}, "");
  section(r, "target",
          reg_params<GateProfile, &GateProfile::target>("the target opening's first register (holding)"), &p,
          false, nullptr);
  section(r, "control", gate_control_params(), &p, false, nullptr);
  section(r, "position",
          reg_params<GateProfile, &GateProfile::position>("the measured opening's first register"), &p, false,
          nullptr);
  section(r, "status", gate_status_params(), &p, false, nullptr);
  section(r, "echo", reg_params<GateProfile, &GateProfile::echo>("the accepted-write counter's register"), &p,
          true, &p.echo.present);
  if (const std::string why = hal::check_profile(p); !why.empty()) r.fail("profile", why);
  return p;
}

hal::SensorProfile load_sensor_profile(const std::string& path) {
  return parse_sensor_profile(path, read_file(path));
}
hal::GateProfile load_gate_profile(const std::string& path) {
  return parse_gate_profile(path, read_file(path));
}

namespace {
bool same(const RegField& a, const RegField& b) {
  return a.present == b.present &&
         (!a.present || (a.table == b.table && a.address == b.address && a.type == b.type &&
                         a.order == b.order && a.scale == b.scale && a.offset == b.offset));
}
}  // namespace

bool same_map(const hal::SensorProfile& a, const hal::SensorProfile& b) {
  return same(a.level, b.level) && same(a.status, b.status) && same(a.counter, b.counter) &&
         a.fault_bit == b.fault_bit && a.out_of_range_bit == b.out_of_range_bit;
}

bool same_map(const hal::GateProfile& a, const hal::GateProfile& b) {
  return same(a.target, b.target) && same(a.control, b.control) && same(a.position, b.position) &&
         same(a.status, b.status) && same(a.echo, b.echo) && a.enable_bit == b.enable_bit &&
         a.halt_bit == b.halt_bit && a.fault_reset_bit == b.fault_reset_bit && a.moving_bit == b.moving_bit &&
         a.reached_bit == b.reached_bit && a.fault_bit == b.fault_bit && a.local_bit == b.local_bit &&
         a.open_limit_bit == b.open_limit_bit && a.closed_limit_bit == b.closed_limit_bit;
}

std::vector<SectionDoc> device_profile_reference() {
  std::vector<SectionDoc> out;
  out.push_back(describe_params<Header>("profile",
                                        "Device profile files (deploy/devices/*.toml), both kinds: what the "
                                        "file describes. No two fields of one table may share a register "
                                        "(refused naming both: a level over its status word would decode "
                                        "the status as a level, a target over the control word would write "
                                        "one into the other).",
                                        std::span<const Param<Header>>(kHeader)));
  const auto lv = reg_params<SensorProfile, &SensorProfile::level>("the level's first register");
  out.push_back(describe_params<SensorProfile>(
      "level", "kind = \"level-sensor\": the level, metres after scaling (required).",
      std::span<const SP>(lv)));
  const auto st = sensor_status_params();
  out.push_back(describe_params<SensorProfile>(
      "status", "kind = \"level-sensor\": the status word (optional).", std::span<const SP>(st)));
  const auto ct = reg_params<SensorProfile, &SensorProfile::counter>("the measurement counter's register");
  out.push_back(describe_params<SensorProfile>(
      "counter",
      "kind = \"level-sensor\": a counter that advances with every new measurement (optional; without it, "
      "a reading is new when the link read it)",
      std::span<const SP>(ct)));
  const auto tg =
      reg_params<GateProfile, &GateProfile::target>("the target opening's first register (holding)");
  out.push_back(describe_params<GateProfile>(
      "target", "kind = \"gate-actuator\": the target opening (written; required).",
      std::span<const GP>(tg)));
  const auto cl = gate_control_params();
  out.push_back(describe_params<GateProfile>(
      "control", "kind = \"gate-actuator\": the control word (written; required).", std::span<const GP>(cl)));
  const auto ps = reg_params<GateProfile, &GateProfile::position>("the measured opening's first register");
  out.push_back(describe_params<GateProfile>(
      "position", "kind = \"gate-actuator\": the measured opening (required).", std::span<const GP>(ps)));
  const auto gs = gate_status_params();
  out.push_back(describe_params<GateProfile>(
      "status", "kind = \"gate-actuator\": the status word (required).", std::span<const GP>(gs)));
  const auto ec = reg_params<GateProfile, &GateProfile::echo>("the accepted-write counter's register");
  out.push_back(describe_params<GateProfile>(
      "echo",
      "kind = \"gate-actuator\": a counter the actuator advances for every command it takes (optional).",
      std::span<const GP>(ec)));
  return out;
}

}  // namespace acequia::formats
