#include "acequia/runtime/scada.hpp"

#include <arpa/inet.h>
#include <fmt/format.h>
#include <modbus/modbus.h>
#include <netinet/in.h>
#include <poll.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <unistd.h>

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
using hal::codec::WordOrder;
namespace m = scada_map;
constexpr WordOrder kOrder = WordOrder::kHighFirst;
constexpr std::uint32_t kIdBase = 0x80000000U;  // SCADA command ids (the operator socket counts from 1)
constexpr std::size_t kMbapBytes = 7;           // transaction, protocol, length, unit id
constexpr std::int64_t kRequestTimeoutNs = 500'000'000;  // a request must arrive whole within 0.5 s
constexpr int kRequestsPerWake = 16;  // a client sending many requests cannot starve the others

std::size_t us(int i) {
  return static_cast<std::size_t>(i);
}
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

struct ScadaServer::Client {
  int fd = -1;
  std::string peer;  // address:port, for the log
  std::int64_t last_ns = 0;
  // The request being received: this thread frames requests itself (MBAP length) from non-blocking
  // reads, so a client that sends a request slowly holds only its own connection, never the thread.
  std::array<std::uint8_t, MODBUS_TCP_MAX_ADU_LENGTH> buf{};
  std::size_t have = 0;
  std::int64_t first_byte_ns = 0;  // when the first byte of the partial request arrived
  // The whole request, from the MBAP length field (valid once the 7-byte header is in).
  std::size_t frame_bytes() const { return 6U + ((static_cast<std::size_t>(buf[4]) << 8) | buf[5]); }
};

struct ScadaServer::Impl {
  struct HrReg {
    bool used = false;     // part of an item (else reserved)
    bool present = false;  // the pool or gate exists on this site
    ScadaItem item;
    int word = 0, width = 1;  // which register of the item, and how many it has
  };
  ScadaConfig cfg;
  modbus_t* ctx = nullptr;
  modbus_mapping_t* map = nullptr;
  int listen_fd = -1;
  std::vector<Client> clients;
  std::array<HrReg, m::kHrSize> hr{};
  std::vector<ScadaItem> allowed;
  loop::Snapshot snap{}, tmp{};
  bool have_snap = false;
  std::uint64_t last_tick = ~0ULL;
  std::int64_t last_change_ns = 0;
  double stall_s = 1.0;
  std::uint32_t next_id = kIdBase;
  std::uint32_t last_checked_id = 0;
  std::uint64_t accepted = 0, refused = 0;
  std::int64_t last_busy_log_ns = 0;
};

ScadaServer::ScadaServer(const Loaded& box, loop::ControlLoop& lp, const SnapshotBus& bus,
                         std::shared_ptr<spdlog::logger> log)
    : box_(box), lp_(lp), bus_(bus), log_(std::move(log)), impl_(std::make_unique<Impl>()) {}

ScadaServer::~ScadaServer() {
  stop();
}

bool ScadaServer::start(std::string* err) {
  Impl& I = *impl_;
  I.cfg = box_.cfg.scada;
  const int np = box_.site.n_pools, ng = box_.site.n_gates;
  auto put = [&](int addr, ScadaItemKind k, int index, int width, bool present) {
    for (int w = 0; w < width; ++w) {
      auto& r = I.hr[us(addr + w)];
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
  for (const auto& name : I.cfg.allowlist) {
    ScadaItem it;
    std::string why;
    if (!parse_scada_item(name, np, ng, &it, &why)) {  // load_box refused these already
      *err = fmt::format("scada.allowlist: {}", why);
      return false;
    }
    I.allowed.push_back(it);
  }
  I.stall_s = std::max(3.0 * box_.cfg.sensor_period_s / box_.cfg.time_scale, 0.2);

  I.ctx = modbus_new_tcp(I.cfg.bind.c_str(), I.cfg.port);
  I.map = modbus_mapping_new(0, 0, m::kHrSize, m::kIrSize);
  if (I.ctx == nullptr || I.map == nullptr) {
    *err =
        fmt::format("cannot set up Modbus TCP on {}:{}: {}", I.cfg.bind, I.cfg.port, modbus_strerror(errno));
    return false;
  }
  I.listen_fd = modbus_tcp_listen(I.ctx, I.cfg.max_clients);
  if (I.listen_fd < 0) {
    const int e = errno;
    *err =
        fmt::format("cannot listen on {}:{} (Modbus TCP): {}{}", I.cfg.bind, I.cfg.port, std::strerror(e),
                    e == EACCES && I.cfg.port < 1024 ? " (ports below 1024 need CAP_NET_BIND_SERVICE)" : "");
    return false;
  }
  std::string allow;
  for (const auto& a : I.cfg.allowlist) allow += (allow.empty() ? "" : ", ") + a;
  log_->info("scada: Modbus TCP on {}:{} unit {}; writes {}", I.cfg.bind, I.cfg.port, I.cfg.unit_id,
             !I.cfg.writes_enabled ? std::string("refused (disabled)")
             : allow.empty()       ? std::string("refused (empty allowlist)")
                                   : "allowed to " + allow);
  I.last_change_ns = mono_ns();
  th_.start("acq-scada", hal::kServiceStackBytes, [this] { run(); });
  return true;
}

void ScadaServer::stop() {
  Impl& I = *impl_;
  if (th_.joinable()) {
    stop_ = true;
    th_.join();
  }
  for (auto& c : I.clients) ::close(c.fd);
  I.clients.clear();
  if (I.listen_fd >= 0) ::close(I.listen_fd);
  I.listen_fd = -1;
  if (I.map != nullptr) modbus_mapping_free(I.map);
  I.map = nullptr;
  if (I.ctx != nullptr) modbus_free(I.ctx);
  I.ctx = nullptr;
}

void ScadaServer::run() {
  Impl& I = *impl_;
  std::array<std::uint8_t, MODBUS_TCP_MAX_ADU_LENGTH> q{};
  const int off = modbus_get_header_length(I.ctx);  // 7: MBAP header; the unit id is its last byte

  // Latest snapshot and whether the loop is alive (its tick advanced recently).
  auto refresh = [&] {
    if (bus_.read(&I.tmp)) {
      I.snap = I.tmp;
      I.have_snap = true;
      if (I.snap.tick != I.last_tick) {
        I.last_tick = I.snap.tick;
        I.last_change_ns = mono_ns();
      }
      // The loop checks every command again; the rules are the same, so this should never fire.
      if ((I.snap.last_command_id & kIdBase) != 0 && I.snap.last_command_id != I.last_checked_id) {
        I.last_checked_id = I.snap.last_command_id;
        if (I.snap.last_command_result != loop::CommandError::kOk)
          log_->warn("scada: the loop refused command {:#x}: {}", I.snap.last_command_id,
                     loop::command_error_name(I.snap.last_command_result));
      }
    }
  };
  auto alive = [&] {
    return I.have_snap && static_cast<double>(mono_ns() - I.last_change_ns) * 1e-9 < I.stall_s;
  };

  // Fill the register tables from the snapshot (reads) -- docs/SCADA.md is this, in words.
  auto fill = [&] {
    const loop::Snapshot& s = I.snap;
    std::uint16_t* ir = I.map->tab_input_registers;
    std::uint16_t* hr = I.map->tab_registers;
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
      b[11] = static_cast<std::uint16_t>(1U | (gs.enabled ? 2U : 0U) | (gs.local ? 4U : 0U) |
                                         (gs.acked ? 8U : 0U));
      hr[m::kHrGateModeBase + g] = static_cast<std::uint16_t>(gs.mode);
      f32(hr + m::kHrManualBase + 2 * g, gs.manual_m);
    }
    ir[0] = m::kMapVersion;
    ir[1] = static_cast<std::uint16_t>(s.n_pools);
    ir[2] = static_cast<std::uint16_t>(s.n_gates);
    ir[3] = static_cast<std::uint16_t>(s.box_mode);
    ir[4] = s.box_faults;
    ir[5] = static_cast<std::uint16_t>((alive() ? 1U : 0U) | (s.monitor_only ? 2U : 0U) |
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
    ir[32] = u16(I.clients.size());
    u32(ir + 34, I.accepted);
    u32(ir + 36, I.refused);
    hr[m::kHrBoxMode] = static_cast<std::uint16_t>(s.box_mode);
  };

  // Refused writes are logged at most 20 a second (a misconfigured or hostile client must not flood
  // the log the logger thread shares); the rest are counted and the count is logged with the next.
  std::int64_t refuse_window_ns = 0;
  int refuse_logged = 0;
  std::uint64_t refuse_suppressed = 0;
  auto refuse = [&](const Client& c, const std::uint8_t* req, unsigned code, const std::string& why) {
    ++I.refused;
    const std::int64_t t = mono_ns();
    if (t - refuse_window_ns > 1'000'000'000LL) {
      refuse_window_ns = t;
      refuse_logged = 0;
    }
    if (refuse_logged < 20) {
      ++refuse_logged;
      log_->warn("scada: write from {} refused ({}): {}{}", c.peer,
                 modbus_strerror(static_cast<int>(MODBUS_ENOBASE + code)), why,
                 refuse_suppressed > 0
                     ? fmt::format(" ({} more refused writes not logged)", refuse_suppressed)
                     : "");
      refuse_suppressed = 0;
    } else {
      ++refuse_suppressed;
    }
    modbus_reply_exception(I.ctx, req, code);
  };

  // FC 6 / FC 16: all or nothing. Writes disabled: ILLEGAL_FUNCTION; a register that is reserved,
  // absent on this site, half of a float or not allowlisted: ILLEGAL_DATA_ADDRESS; a value that fails
  // the operator-command rules: ILLEGAL_DATA_VALUE; else every command is queued for the loop.
  auto write = [&](const Client& c, const std::uint8_t* req, int len) {
    const int fc = req[off];
    if (len < off + 5) return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE, "short request");
    const int addr = (req[off + 1] << 8) | req[off + 2];
    std::array<std::uint16_t, MODBUS_MAX_WRITE_REGISTERS> v{};
    int n = 1;
    if (fc == MODBUS_FC_WRITE_SINGLE_REGISTER) {
      v[0] = static_cast<std::uint16_t>((req[off + 3] << 8) | req[off + 4]);
    } else {
      n = (req[off + 3] << 8) | req[off + 4];
      const int bytes = len > off + 5 ? req[off + 5] : -1;
      if (n < 1 || n > MODBUS_MAX_WRITE_REGISTERS || bytes != 2 * n || len < off + 6 + 2 * n)
        return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE, fmt::format("bad quantity {}", n));
      for (int i = 0; i < n; ++i)
        v[us(i)] = static_cast<std::uint16_t>((req[off + 6 + 2 * i] << 8) | req[off + 7 + 2 * i]);
    }
    const std::string what = n == 1 ? fmt::format("holding register {}", addr)
                                    : fmt::format("holding registers {}..{}", addr, addr + n - 1);
    if (!I.cfg.writes_enabled)
      return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_FUNCTION, what + ": writes are disabled");
    if (addr + n > m::kHrSize)
      return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS, what + ": outside the map");
    std::array<loop::Command, MODBUS_MAX_WRITE_REGISTERS> cmds{};
    std::size_t nc = 0;
    for (int i = 0; i < n;) {
      const Impl::HrReg& r = I.hr[us(addr + i)];
      if (!r.used || !r.present)
        return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS,
                      fmt::format("{}: register {} is not a writable item of this site", what, addr + i));
      if (r.word != 0 || i + r.width > n)
        return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS,
                      fmt::format("{}: {} is a 32-bit float: write both registers ({} and {}) in one FC 16",
                                  what, item_name(r.item), addr + i - r.word, addr + i - r.word + 1));
      if (std::none_of(I.allowed.begin(), I.allowed.end(),
                       [&](const ScadaItem& a) { return same(a, r.item); }))
        return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS,
                      fmt::format("{}: {} is not in scada.allowlist", what, item_name(r.item)));
      loop::Command cmd;
      cmd.index = static_cast<std::int16_t>(r.item.index);
      const std::uint16_t raw = v[us(i)];
      bool value_ok = true;
      switch (r.item.kind) {
        case ScadaItemKind::kSetpoint:
          cmd.kind = loop::CommandKind::kSetpoint;
          cmd.value = static_cast<double>(hal::codec::get_f32(&v[us(i)], kOrder));
          break;
        case ScadaItemKind::kManual:
          cmd.kind = loop::CommandKind::kManualOpening;
          cmd.value = static_cast<double>(hal::codec::get_f32(&v[us(i)], kOrder));
          break;
        case ScadaItemKind::kGateMode:
        case ScadaItemKind::kBoxMode:
          cmd.kind = r.item.kind == ScadaItemKind::kGateMode ? loop::CommandKind::kMode
                                                             : loop::CommandKind::kBoxMode;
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
        return refuse(c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE,
                      fmt::format("{}: {} = {} is not a valid value", what, item_name(r.item), raw));
      if (const auto e = loop::validate_command(cmd, box_.site, box_.cfg.loop); e != loop::CommandError::kOk)
        return refuse(
            c, req, MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE,
            fmt::format("{}: {} = {}: {}", what, item_name(r.item), cmd.value, loop::command_error_name(e)));
      cmds[nc++] = cmd;
      i += r.width;
    }
    for (std::size_t k = 0; k < nc; ++k) {
      cmds[k].id = I.next_id++;
      if (I.next_id == 0) I.next_id = kIdBase;
    }
    if (!lp_.submit_all(cmds.data(), nc)) {  // all of the write or none of it
      ++I.refused;
      log_->warn("scada: write from {}: command queue full; nothing applied", c.peer);
      modbus_reply_exception(I.ctx, req, MODBUS_EXCEPTION_SLAVE_OR_SERVER_BUSY);
      return;
    }
    for (std::size_t k = 0; k < nc; ++k) {
      ++I.accepted;
      log_->info("operator command accepted (scada from {}): {}", c.peer, describe(cmds[k]));
    }
    modbus_reply(I.ctx, req, len, I.map);  // the normal echo (the table itself is refilled on every read)
  };

  auto handle = [&](Client& c, int len) {
    if (len < off + 1) return;
    const int unit = q[us(off - 1)], fc = q[us(off)];
    if (unit != I.cfg.unit_id) {
      // Not this unit: answer at once (exception 0x0B) instead of letting the client time out.
      log_->debug("scada: request from {} for unit {} (this is unit {})", c.peer, unit, I.cfg.unit_id);
      modbus_reply_exception(I.ctx, q.data(), MODBUS_EXCEPTION_GATEWAY_TARGET);
      return;
    }
    switch (fc) {
      case MODBUS_FC_READ_HOLDING_REGISTERS:
      case MODBUS_FC_READ_INPUT_REGISTERS:
        if (len != off + 5) {  // function, address, quantity: nothing more, nothing less
          modbus_reply_exception(I.ctx, q.data(), MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE);
          return;
        }
        refresh();
        if (!I.have_snap) {
          modbus_reply_exception(I.ctx, q.data(), MODBUS_EXCEPTION_SLAVE_OR_SERVER_FAILURE);
          return;
        }
        fill();
        modbus_reply(I.ctx, q.data(), len, I.map);
        return;
      case MODBUS_FC_WRITE_SINGLE_REGISTER:
      case MODBUS_FC_WRITE_MULTIPLE_REGISTERS:
        write(c, q.data(), len);
        return;
      default:
        modbus_reply_exception(I.ctx, q.data(), MODBUS_EXCEPTION_ILLEGAL_FUNCTION);
        return;
    }
  };

  // A request begun and not finished in time: the client is dropped (it cannot hold the thread, only
  // its own connection, and only for this long).
  auto stalled = [&](const Client& c, std::int64_t now) {
    if (c.have == 0 || now - c.first_byte_ns <= kRequestTimeoutNs) return false;
    log_->warn("scada: {} sent {} bytes of a request and not the rest within {} s, disconnected", c.peer,
               c.have, 1e-9 * static_cast<double>(kRequestTimeoutNs));
    return true;
  };

  // Reads what the client has sent (never waiting), frames requests by their MBAP header and serves
  // each complete one. False: drop the client (closed, malformed header, request not completed in
  // time, or its replies are not being read).
  auto receive = [&](Client& c, std::int64_t now) {
    for (int served = 0; served < kRequestsPerWake; ++served) {
      const std::size_t want = c.have < kMbapBytes ? kMbapBytes - c.have : c.frame_bytes() - c.have;
      const ssize_t r = ::recv(c.fd, c.buf.data() + c.have, want, MSG_DONTWAIT);
      if (r == 0) return false;  // closed by the client
      if (r < 0) {
        if (errno == EINTR) continue;
        if (errno != EAGAIN && errno != EWOULDBLOCK) return false;
        break;  // nothing more for now
      }
      if (c.have == 0) c.first_byte_ns = now;
      c.have += static_cast<std::size_t>(r);
      c.last_ns = now;
      if (c.have == kMbapBytes) {
        const unsigned proto = (c.buf[2] << 8) | c.buf[3], length = (c.buf[4] << 8) | c.buf[5];
        if (proto != 0 || length < 2 || length + 6 > c.buf.size()) {
          log_->warn("scada: {} sent a malformed Modbus TCP header (protocol id {}, length {}), disconnected",
                     c.peer, proto, length);
          return false;
        }
      }
      if (c.have < kMbapBytes || c.have < c.frame_bytes()) continue;
      const int len = static_cast<int>(c.have);
      std::copy_n(c.buf.begin(), c.have, q.begin());
      std::fill(q.begin() + len, q.end(), std::uint8_t{0});
      c.have = 0;
      modbus_set_socket(I.ctx, c.fd);
      errno = 0;
      handle(c, len);
      if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EPIPE || errno == ECONNRESET) {
        // The client does not read its replies (send timed out) or is gone: drop it, so it can
        // neither stall this thread nor hold a client slot.
        log_->warn("scada: {} not reading its replies, disconnected", c.peer);
        return false;
      }
    }
    return !stalled(c, now);
  };

  std::vector<pollfd> pfd;
  while (!stop_) {
    pfd.clear();
    pfd.push_back(pollfd{I.listen_fd, POLLIN, 0});
    for (const auto& c : I.clients) pfd.push_back(pollfd{c.fd, POLLIN, 0});
    const int rc = ::poll(pfd.data(), pfd.size(), 100);
    refresh();
    if (rc < 0) {
      if (errno == EINTR) continue;
      log_->error("scada: poll: {}", std::strerror(errno));
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
      continue;
    }
    const std::int64_t now = mono_ns();
    // Requests first (the client list below is changed only after).
    std::vector<std::size_t> gone;
    for (std::size_t k = 0; k < I.clients.size(); ++k) {
      Client& c = I.clients[k];
      const short ev = pfd[k + 1].revents;
      if ((ev & (POLLIN | POLLHUP | POLLERR)) != 0) {
        if (!receive(c, now)) gone.push_back(k);
      } else if (stalled(c, now)) {
        gone.push_back(k);
      } else if (static_cast<double>(now - c.last_ns) * 1e-9 > I.cfg.idle_timeout_s) {
        log_->info("scada: {} idle for {} s, disconnected", c.peer, I.cfg.idle_timeout_s);
        gone.push_back(k);
      }
    }
    for (auto it = gone.rbegin(); it != gone.rend(); ++it) {
      log_->debug("scada: {} disconnected", I.clients[*it].peer);
      ::close(I.clients[*it].fd);
      I.clients.erase(I.clients.begin() + static_cast<std::ptrdiff_t>(*it));
    }
    if ((pfd[0].revents & POLLIN) != 0) {
      sockaddr_in sa{};
      socklen_t sl = sizeof(sa);
      const int fd = ::accept4(I.listen_fd, reinterpret_cast<sockaddr*>(&sa), &sl, SOCK_CLOEXEC);
      if (fd >= 0) {
        char ip[INET_ADDRSTRLEN] = "?";
        ::inet_ntop(AF_INET, &sa.sin_addr, ip, sizeof(ip));
        const std::string peer = fmt::format("{}:{}", ip, ntohs(sa.sin_port));
        if (static_cast<int>(I.clients.size()) >= I.cfg.max_clients) {
          if (now - I.last_busy_log_ns > 10'000'000'000LL) {
            log_->warn("scada: connection from {} closed: already {} clients (scada.max_clients)", peer,
                       I.clients.size());
            I.last_busy_log_ns = now;
          }
          ::close(fd);
        } else {
          // A reply that cannot be sent within 0.5 s (the client stopped reading) fails instead of
          // blocking this thread; the client is then dropped.
          // The send buffer is kept small (replies are at most 260 bytes; a client more than
          // ~60 replies behind is not reading), so such a client is found quickly.
          const timeval tv{0, 500000};
          ::setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof tv);
          const int sndbuf = 16384;
          ::setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &sndbuf, sizeof sndbuf);
          log_->info("scada: client {} connected", peer);
          I.clients.push_back(Client{fd, peer, now});
        }
      }
    }
  }
}

}  // namespace acequia::runtime
