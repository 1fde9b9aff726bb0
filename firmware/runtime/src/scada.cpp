#include "acequia/runtime/scada.hpp"
#include "acequia/control/index.hpp"

#include <arpa/inet.h>
#include <fmt/format.h>
#include <netinet/in.h>
#include <poll.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <unistd.h>
#include <chrono>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstring>

#include "acequia/hal/codec.hpp"
#include "acequia/runtime/box_config.hpp"
#include "acequia/runtime/rt.hpp"
#include "acequia/runtime/status_text.hpp"

namespace acequia::runtime {
namespace {
// A reader waits up to this long for a consistent copy of the loop's snapshot (Seqlock::read_waiting).
constexpr std::chrono::milliseconds kSnapshotWait{100};
}  // namespace
namespace {
using hal::codec::WordOrder;
namespace m = scada_map;
constexpr WordOrder kOrder = WordOrder::kHighFirst;
constexpr std::uint32_t kIdBase = 0x80000000U;
// A write is answered within this (applied by the loop and saved), or with exception 0x04.
constexpr std::int64_t kWriteAnswerTimeoutNs =
    5'000'000'000;  // SCADA command ids (the operator socket counts from 1)

using acequia::us;
std::uint16_t u16(std::uint64_t v) {  // saturating
  return static_cast<std::uint16_t>(std::min<std::uint64_t>(v, 0xFFFF));
}
bool parse_index(std::string_view s, int n, int* out) {
  int v = 0;
  const auto r = std::from_chars(s.data(), s.data() + s.size(), v);
  if (r.ec != std::errc() || r.ptr != s.data() + s.size() || v < 1 || v > n) return false;
  *out = v - 1;
  return true;
}
bool same(const ScadaItem& a, const ScadaItem& b) {
  return a.kind == b.kind && a.index == b.index;
}
std::string item_name(const ScadaItem& it) {
  switch (it.kind) {
    case ScadaItemKind::kBoxMode:
      return "mode.box";
    case ScadaItemKind::kAck:
      return "ack";
    case ScadaItemKind::kRearm:
      return "rearm";
    case ScadaItemKind::kSetpoint:
      return fmt::format("setpoint.{}", it.index + 1);
    case ScadaItemKind::kGateMode:
      return fmt::format("mode.{}", it.index + 1);
    case ScadaItemKind::kManual:
      return fmt::format("manual.{}", it.index + 1);
  }
  return "?";
}
std::string describe(const loop::Command& c) {
  switch (c.kind) {
    case loop::CommandKind::kSetpoint:
      return fmt::format("setpoint {} {:.4f}", c.index + 1, c.value);
    case loop::CommandKind::kMode:
      return fmt::format("mode {} {}", c.index + 1, loop::mode_name(c.mode));
    case loop::CommandKind::kBoxMode:
      return fmt::format("mode all {}", loop::mode_name(c.mode));
    case loop::CommandKind::kManualOpening:
      return fmt::format("manual {} {:.4f}", c.index + 1, c.value);
    case loop::CommandKind::kAck:
      return "ack";
    case loop::CommandKind::kRearm:
      return "rearm";
  }
  return "?";
}
}  // namespace

bool parse_scada_item(std::string_view name, int n_pools, int n_gates, ScadaItem* out, std::string* why) {
  const auto fail = [&] {
    *why = fmt::format(
        "'{}' is not a writable SCADA item of this site (known: setpoint.1..{}, mode.1..{}, manual.1..{}, "
        "mode.box, ack, rearm)",
        name, n_pools, n_gates, n_gates);
    return false;
  };
  ScadaItem it;
  if (name == "mode.box") {
    it.kind = ScadaItemKind::kBoxMode;
  } else if (name == "ack") {
    it.kind = ScadaItemKind::kAck;
  } else if (name == "rearm") {
    it.kind = ScadaItemKind::kRearm;
  } else {
    const auto dot = name.find('.');
    if (dot == std::string_view::npos) return fail();
    const std::string_view head = name.substr(0, dot), num = name.substr(dot + 1);
    if (head == "setpoint") {
      it.kind = ScadaItemKind::kSetpoint;
      if (!parse_index(num, n_pools, &it.index)) return fail();
    } else if (head == "mode") {
      it.kind = ScadaItemKind::kGateMode;
      if (!parse_index(num, n_gates, &it.index)) return fail();
    } else if (head == "manual") {
      it.kind = ScadaItemKind::kManual;
      if (!parse_index(num, n_gates, &it.index)) return fail();
    } else {
      return fail();
    }
  }
  *out = it;
  return true;
}

// ---------------------------------------------------------------------------------------------

ScadaMap::ScadaMap(const control::PlantModel& site, const loop::LoopConfig& loop_cfg, const ScadaConfig& cfg,
                   Submit submit, Log log)
    : site_(site),
      loop_(loop_cfg),
      cfg_(cfg),
      submit_(std::move(submit)),
      log_(std::move(log)),
      next_id_(kIdBase) {
  const int np = site.n_pools, ng = site.n_gates;
  auto put = [&](int addr, ScadaItemKind k, int index, int width, bool present) {
    for (int w = 0; w < width; ++w) {
      auto& r = hr_map_[us(addr + w)];
      r.used = true;
      r.present = present;
      r.item = ScadaItem{k, index};
      r.word = w;
      r.width = width;
    }
  };
  put(m::kHrBoxMode, ScadaItemKind::kBoxMode, -1, 1, true);
  put(m::kHrAck, ScadaItemKind::kAck, -1, 1, true);
  put(m::kHrRearm, ScadaItemKind::kRearm, -1, 1, true);
  for (int p = 0; p < control::kMaxPools; ++p)
    put(m::kHrSetpointBase + 2 * p, ScadaItemKind::kSetpoint, p, 2, p < np);
  for (int g = 0; g < control::kMaxGates; ++g) {
    put(m::kHrGateModeBase + g, ScadaItemKind::kGateMode, g, 1, g < ng);
    put(m::kHrManualBase + 2 * g, ScadaItemKind::kManual, g, 2, g < ng);
  }
  for (const auto& name : cfg_.allowlist) {
    ScadaItem it;
    std::string why;
    if (parse_scada_item(name, np, ng, &it, &why)) allowed_.push_back(it);  // load_box refused the others
  }
}

void ScadaMap::set_snapshot(const loop::Snapshot& s, bool alive, std::size_t clients) {
  snap_ = s;
  have_snap_ = true;
  alive_ = alive;
  clients_ = clients;
}

// Fill the register tables from the snapshot (reads) -- docs/SCADA.md is this, in words.
void ScadaMap::fill() {
  const loop::Snapshot& s = snap_;
  std::uint16_t* ir = ir_.data();
  std::uint16_t* hr = hr_.data();
  std::fill(ir, ir + m::kIrSize, std::uint16_t{0});
  std::fill(hr, hr + m::kHrSize, std::uint16_t{0});
  auto f32 = [](std::uint16_t* at, double v) { hal::codec::put_f32(static_cast<float>(v), kOrder, at); };
  auto u32 = [](std::uint16_t* at, std::uint64_t v) {
    hal::codec::put_u32(static_cast<std::uint32_t>(v & 0xFFFFFFFFULL), kOrder, at);
  };
  bool pool_fault = false, gate_fault = false, unacked = false;
  for (int p = 0; p < s.n_pools; ++p) {
    const auto& ps = s.pools[us(p)];
    pool_fault = pool_fault || ps.faults != 0;
    unacked = unacked || (ps.faults != 0 && !ps.acked);
    std::uint16_t* b = ir + m::kIrPoolBase + m::kIrStride * p;
    f32(b + 0, ps.level_m);
    f32(b + 2, ps.setpoint_m);
    f32(b + 4, ps.target_m);
    f32(b + 6, ps.residual_m);
    f32(b + 8, ps.disturbance_rate_m_s);
    f32(b + 10, ps.age_s);
    b[12] = static_cast<std::uint16_t>(ps.quality);
    b[13] = ps.faults;
    b[14] = static_cast<std::uint16_t>(1U | (ps.valid ? 2U : 0U) | (ps.acked ? 4U : 0U));
    f32(hr + m::kHrSetpointBase + 2 * p, ps.target_m);
  }
  for (int g = 0; g < s.n_gates; ++g) {
    const auto& gs = s.gates[us(g)];
    gate_fault = gate_fault || gs.faults != 0;
    unacked = unacked || (gs.faults != 0 && !gs.acked);
    std::uint16_t* b = ir + m::kIrGateBase + m::kIrStride * g;
    f32(b + 0, gs.position_m);
    f32(b + 2, gs.command_m);
    f32(b + 4, gs.manual_m);
    f32(b + 6, gs.would_command_m);
    b[8] = static_cast<std::uint16_t>(gs.mode);
    b[9] = static_cast<std::uint16_t>(gs.reason);
    b[10] = gs.faults;
    b[11] =
        static_cast<std::uint16_t>(1U | (gs.enabled ? 2U : 0U) | (gs.local ? 4U : 0U) | (gs.acked ? 8U : 0U));
    hr[m::kHrGateModeBase + g] = static_cast<std::uint16_t>(gs.mode);
    f32(hr + m::kHrManualBase + 2 * g, gs.manual_m);
  }
  ir[0] = m::kMapVersion;
  ir[1] = static_cast<std::uint16_t>(s.n_pools);
  ir[2] = static_cast<std::uint16_t>(s.n_gates);
  ir[3] = static_cast<std::uint16_t>(s.box_mode);
  ir[4] = s.box_faults;
  ir[5] = static_cast<std::uint16_t>((alive_ ? 1U : 0U) | (s.monitor_only ? 2U : 0U) |
                                     (pool_fault ? 4U : 0U) | (gate_fault ? 8U : 0U) |
                                     (s.box_faults != 0 ? 16U : 0U) | (unacked ? 32U : 0U));
  ir[6] = static_cast<std::uint16_t>(s.auto_law);
  ir[7] = static_cast<std::uint16_t>(s.tick & 0xFFFFU);
  u32(ir + 8, s.tick);
  f32(ir + 10, 1e6 * s.timing.last_tick_s);
  f32(ir + 12, 1e6 * s.timing.max_tick_s);
  u32(ir + 14, s.timing.overruns);
  u32(ir + 16, s.timing.skipped_periods);
  ir[18] = u16(s.timing.consecutive_overruns);
  ir[19] = static_cast<std::uint16_t>(s.last_command_result);
  f32(ir + 20, 1e6 * s.timing.last_wake_latency_s);
  f32(ir + 22, 1e6 * s.timing.max_wake_latency_s);
  u32(ir + 24, s.events_dropped);
  u32(ir + 26, s.invalid_samples);
  u32(ir + 28, s.hal_errors);
  u32(ir + 30, s.commands);
  ir[32] = u16(clients_);
  u32(ir + 34, accepted_);
  u32(ir + 36, refused_);
  hr[m::kHrBoxMode] = static_cast<std::uint16_t>(s.box_mode);
}

// Refused writes are logged at most 20 a second (a misconfigured or hostile client must not flood
// the log the logger thread shares); the rest are counted and the count is logged with the next.
std::uint8_t ScadaMap::refuse(const std::string& peer, std::uint8_t code, const std::string& why) {
  ++refused_;
  const std::int64_t t = mono_ns();
  if (t - refuse_window_ns_ > 1'000'000'000LL) {
    refuse_window_ns_ = t;
    refuse_logged_ = 0;
  }
  if (refuse_logged_ < 20) {
    ++refuse_logged_;
    if (log_)
      log_(3, fmt::format("scada: write from {} refused (exception 0x{:02X}): {}{}", peer, code, why,
                          refuse_suppressed_ > 0
                              ? fmt::format(" ({} more refused writes not logged)", refuse_suppressed_)
                              : ""));
    refuse_suppressed_ = 0;
  } else {
    ++refuse_suppressed_;
  }
  return code;
}

// FC 6 / FC 16, all or nothing: a register that is reserved, absent on this site, half of a float or
// not allowlisted: ILLEGAL_DATA_ADDRESS; a value that fails the operator-command rules:
// ILLEGAL_DATA_VALUE; else every command is queued for the loop (0: the normal echo).
std::uint8_t ScadaMap::check_write(int addr, const std::uint16_t* v, int n, const std::string& peer) {
  const std::string what = n == 1 ? fmt::format("holding register {}", addr)
                                  : fmt::format("holding registers {}..{}", addr, addr + n - 1);
  std::array<loop::Command, hal::mb::kMaxWriteRegisters> cmds{};
  std::size_t nc = 0;
  for (int i = 0; i < n;) {
    const HrReg& r = hr_map_[us(addr + i)];
    if (!r.used || !r.present)
      return refuse(peer, hal::mb::kExIllegalAddress,
                    fmt::format("{}: register {} is not a writable item of this site", what, addr + i));
    if (r.word != 0 || i + r.width > n)
      return refuse(peer, hal::mb::kExIllegalAddress,
                    fmt::format("{}: {} is a 32-bit float: write both registers ({} and {}) in one FC 16",
                                what, item_name(r.item), addr + i - r.word, addr + i - r.word + 1));
    if (std::none_of(allowed_.begin(), allowed_.end(), [&](const ScadaItem& a) { return same(a, r.item); }))
      return refuse(peer, hal::mb::kExIllegalAddress,
                    fmt::format("{}: {} is not in scada.allowlist", what, item_name(r.item)));
    loop::Command cmd;
    cmd.index = static_cast<std::int16_t>(r.item.index);
    const std::uint16_t raw = v[i];
    bool value_ok = true;
    switch (r.item.kind) {
      case ScadaItemKind::kSetpoint:
        cmd.kind = loop::CommandKind::kSetpoint;
        cmd.value = static_cast<double>(hal::codec::get_f32(&v[i], kOrder));
        break;
      case ScadaItemKind::kManual:
        cmd.kind = loop::CommandKind::kManualOpening;
        cmd.value = static_cast<double>(hal::codec::get_f32(&v[i], kOrder));
        break;
      case ScadaItemKind::kGateMode:
      case ScadaItemKind::kBoxMode:
        cmd.kind =
            r.item.kind == ScadaItemKind::kGateMode ? loop::CommandKind::kMode : loop::CommandKind::kBoxMode;
        value_ok = raw <= static_cast<std::uint16_t>(loop::Mode::kHold);
        cmd.mode = static_cast<loop::Mode>(value_ok ? raw : 0);
        cmd.value = raw;
        break;
      case ScadaItemKind::kAck:
      case ScadaItemKind::kRearm:
        cmd.kind = r.item.kind == ScadaItemKind::kAck ? loop::CommandKind::kAck : loop::CommandKind::kRearm;
        value_ok = raw == 1;
        cmd.value = raw;
        break;
    }
    if (!value_ok)
      return refuse(peer, hal::mb::kExIllegalValue,
                    fmt::format("{}: {} = {} is not a valid value", what, item_name(r.item), raw));
    if (const auto e = loop::validate_command(cmd, site_, loop_); e != loop::CommandError::kOk)
      return refuse(
          peer, hal::mb::kExIllegalValue,
          fmt::format("{}: {} = {}: {}", what, item_name(r.item), cmd.value, loop::command_error_name(e)));
    cmds[nc++] = cmd;
    i += r.width;
  }
  for (std::size_t k = 0; k < nc; ++k) {
    cmds[k].id = next_id_++;
    if (next_id_ == 0) next_id_ = kIdBase;
  }
  if (!submit_(cmds.data(), nc)) {  // all of the write or none of it
    ++refused_;
    if (log_) log_(3, fmt::format("scada: write from {}: command queue full; nothing applied", peer));
    return hal::mb::kExBusy;
  }
  submitted_.clear();
  submitted_what_.clear();
  for (std::size_t k = 0; k < nc; ++k) {
    ++accepted_;
    submitted_.push_back(cmds[k].id);
    submitted_what_.push_back(describe(cmds[k]));
  }
  return 0;
}

bool ScadaMap::take_submitted(std::vector<std::uint32_t>* ids, std::vector<std::string>* what) {
  if (submitted_.empty()) return false;
  ids->swap(submitted_);
  what->swap(submitted_what_);
  submitted_.clear();
  submitted_what_.clear();
  return true;
}

std::size_t ScadaMap::handle(std::uint8_t unit, const std::uint8_t* pdu, std::size_t n, std::uint8_t* out,
                             const std::string& peer) {
  if (n < 1) return hal::mb::exception_pdu(0, hal::mb::kExIllegalFunction, out);
  const std::uint8_t fc = pdu[0];
  if (unit != cfg_.unit_id) {
    // Not this unit: answer at once (exception 0x0B) instead of letting the client time out.
    return hal::mb::exception_pdu(fc, hal::mb::kExGatewayTarget, out);
  }
  const hal::mb::RegisterTable t{ir_.data(), m::kIrSize, hr_.data(), m::kHrSize};
  switch (fc) {
    case hal::mb::kFcReadHolding:
    case hal::mb::kFcReadInput:
      if (!have_snap_ && n == 5) return hal::mb::exception_pdu(fc, hal::mb::kExServerFailure, out);
      fill();
      return hal::mb::respond(t, pdu, n, out);
    case hal::mb::kFcWriteSingle:
    case hal::mb::kFcWriteMultiple:
      if (!cfg_.writes_enabled) {
        refuse(peer, hal::mb::kExIllegalFunction, "writes are disabled (scada.writes_enabled = false)");
        return hal::mb::exception_pdu(fc, hal::mb::kExIllegalFunction, out);
      }
      return hal::mb::respond(t, pdu, n, out, [&](int addr, const std::uint16_t* v, int cnt) {
        return check_write(addr, v, cnt, peer);
      });
    default:
      return hal::mb::exception_pdu(fc, hal::mb::kExIllegalFunction, out);
  }
}

// ---------------------------------------------------------------------------------------------

ScadaServer::ScadaServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                         std::shared_ptr<spdlog::logger> log, StateKeeper* keeper)
    : box_(box), lp_(lp), bus_(bus), log_(std::move(log)), keeper_(keeper) {}

ScadaServer::~ScadaServer() {
  stop();
}

bool ScadaServer::start(std::string* err) {
  const ScadaConfig& sc = box_.cfg.scada;
  auto lg = [this](int level, const std::string& line) {
    if (level >= 3)
      log_->warn("{}", line);
    else
      log_->info("{}", line);
  };
  map_ = std::make_unique<ScadaMap>(
      box_.site, box_.cfg.loop, sc,
      [this](const loop::Command* c, std::size_t n) { return lp_.submit_all(c, n); }, lg);
  stall_s_ = std::max(3.0 * box_.cfg.sensor_period_s / box_.cfg.time_scale, 0.2);
  hal::mb::TcpServerConfig tc;
  tc.bind = sc.bind;
  tc.port = sc.port;
  tc.max_clients = sc.max_clients;
  tc.max_clients_per_peer = sc.max_clients_per_peer;
  tc.evict_idle_after_s = sc.evict_idle_after_s;
  tc.idle_timeout_s = sc.idle_timeout_s;
  auto handler = [this](std::uint8_t unit, const std::uint8_t* pdu, std::size_t n, std::uint8_t* out,
                        const std::string& peer) {
    refresh();
    const std::size_t rl = map_->handle(unit, pdu, n, out, peer);
    Pending p;
    if (!map_->take_submitted(&p.ids, &p.what)) return rl;
    // A write that queued commands: answered (with this echo) once applied and durable.
    std::copy(out, out + rl, p.echo.begin());
    p.echo_len = rl;
    p.fc = pdu[0];
    p.deadline_ns = mono_ns() + kWriteAnswerTimeoutNs;
    p.peer = peer;
    pending_[tcp_.current_ticket()] = std::move(p);
    return hal::mb::ModbusTcpServer::kDeferReply;
  };
  auto tcp_log = [this](int level, const std::string& line) {
    if (level >= 3)
      log_->warn("scada: {}", line);
    else
      log_->info("scada: {}", line);
  };
  if (!tcp_.listen(tc, handler, tcp_log, err)) return false;
  tcp_.set_resume([this](std::uint64_t ticket, std::uint8_t* out) { return resume(ticket, out); });
  std::string allow;
  for (const auto& a : sc.allowlist) allow += (allow.empty() ? "" : ", ") + a;
  log_->info("scada: Modbus TCP on {}:{} unit {}; writes {}", sc.bind, sc.port, sc.unit_id,
             !sc.writes_enabled ? std::string("refused (disabled)")
             : allow.empty()    ? std::string("refused (empty allowlist)")
                                : "allowed to " + allow);
  last_change_ns_ = mono_ns();
  return th_.start(
      "acq-scada", hal::kServiceStackBytes, [this] { run(); }, err);
}

void ScadaServer::stop() {
  if (th_.joinable()) {
    stop_ = true;
    th_.join();
  }
  tcp_.close_all();
}

// Latest snapshot and whether the loop is alive (its tick advanced recently).
void ScadaServer::refresh() {
  if (!bus_.read_waiting(&tmp_, kSnapshotWait)) return;
  if (tmp_.tick != last_tick_) {
    last_tick_ = tmp_.tick;
    last_change_ns_ = mono_ns();
  }
  // The loop checks every command again; the rules are the same, so this should never fire.
  loop::CommandResult res;
  if ((tmp_.last_command_id & kIdBase) != 0 && tmp_.last_command_id != last_checked_id_ &&
      loop::find_command_result(tmp_, tmp_.last_command_id, &res)) {
    last_checked_id_ = tmp_.last_command_id;
    if (res.error != loop::CommandError::kOk)
      log_->warn("scada: the loop refused command {:#x}: {}", res.id, loop::command_error_name(res.error));
  }
  const bool alive = static_cast<double>(mono_ns() - last_change_ns_) * 1e-9 < stall_s_;
  map_->set_snapshot(tmp_, alive, tcp_.clients());
}

// A deferred write: the loop's verdict on each of its commands, then the keeper's save. Answered
// with the write's normal echo once durable; with exception 0x04 (server device failure) when the
// loop refused a command (a re-arm whose cause is still there), the save failed, or neither came
// within kWriteAnswerTimeoutNs.
std::size_t ScadaServer::resume(std::uint64_t ticket, std::uint8_t* out) {
  const auto it = pending_.find(ticket);
  if (it == pending_.end())
    return out == nullptr ? 0 : hal::mb::exception_pdu(0, hal::mb::kExServerFailure, out);
  Pending& p = it->second;
  if (out == nullptr) {  // the client is gone
    pending_.erase(it);
    return 0;
  }
  refresh();
  const std::int64_t now = mono_ns();
  auto fail = [&](const std::string& why) {
    std::string what;
    for (const auto& w : p.what) what += (what.empty() ? "" : ", ") + w;
    log_->warn("scada: write from {} ({}) answered with exception 0x04: {}", p.peer, what, why);
    const std::size_t n = hal::mb::exception_pdu(p.fc, hal::mb::kExServerFailure, out);
    pending_.erase(it);
    return n;
  };
  if (p.need_gen == 0) {
    bool all = true;
    for (const std::uint32_t id : p.ids) {
      loop::CommandResult res;
      if (!loop::find_command_result(tmp_, id, &res)) {
        all = false;
        continue;
      }
      if (res.error != loop::CommandError::kOk)
        return fail(fmt::format(
            "the loop refused it: {}{}", loop::command_error_name(res.error),
            res.error == loop::CommandError::kStillLatched
                ? " (" + loop::describe_still_latched(res.detail, tmp_.n_pools, tmp_.n_gates) + ")"
                : std::string()));
    }
    if (!all)
      return now > p.deadline_ns ? fail("the loop did not apply it in time")
                                 : hal::mb::ModbusTcpServer::kDeferReply;
    p.need_gen = std::max<std::uint64_t>(tmp_.state_gen, 1);
    if (keeper_ != nullptr) keeper_->nudge();
  }
  if (keeper_ != nullptr && keeper_->durable_gen() < p.need_gen) {
    if (keeper_->failed_gen() >= p.need_gen)
      return fail("applied, but the state could not be saved (" + keeper_->stats().last_error +
                  "): it would not survive a restart");
    if (now > p.deadline_ns) return fail("applied, but not saved in time: it may not survive a restart");
    return hal::mb::ModbusTcpServer::kDeferReply;
  }
  for (const auto& w : p.what) log_->info("operator command accepted (scada from {}): {}", p.peer, w);
  std::copy(p.echo.begin(), p.echo.begin() + static_cast<std::ptrdiff_t>(p.echo_len), out);
  const std::size_t n = p.echo_len;
  pending_.erase(it);
  return n;
}

void ScadaServer::run() {
  while (!stop_) tcp_.serve(100);
}

}  // namespace acequia::runtime
