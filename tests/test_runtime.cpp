// The firmware runtime's pure parts: the operator command language (strict numbers), the rotating
// file, the journal sink's priorities and structured fields, strict number parsing.
#include <fmt/format.h>
#include <gtest/gtest.h>
#include <spdlog/spdlog.h>

#include <filesystem>
#include <fstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "acequia/formats/site.hpp"
#include "acequia/formats/strict_number.hpp"
#include "acequia/formats/toml_util.hpp"
#include "acequia/hal/guarded_main.hpp"
#include "acequia/runtime/log.hpp"
#include "acequia/runtime/operator_command.hpp"
#include "acequia/runtime/rotating_file.hpp"
#include "acequia/runtime/schedule.hpp"

using namespace acequia;

namespace {
const control::PlantModel& site() {
  static const control::PlantModel m = formats::load_site(std::string(ACEQUIA_SITE_DIR) + "/site.toml");
  return m;
}
runtime::OperatorRequest parse(const std::string& line) {
  return runtime::parse_operator_line(line, site(), loop::LoopConfig{});
}
}  // namespace

TEST(StrictNumber, WholeTokensInRangeOnly) {
  long v = 0;
  EXPECT_TRUE(formats::parse_int("3", 1, 3, &v));
  EXPECT_EQ(v, 3);
  for (const char* bad : {"", "4", "0", "1.9", "10abc", " 1", "1 ", "+1", "0x1", "1099511627777", "65537",
                          "-2147483648", "9223372036854775808"})
    EXPECT_FALSE(formats::parse_int(bad, 1, 3, &v)) << bad;
  double d = 0;
  EXPECT_TRUE(formats::parse_real("0.85", &d));
  EXPECT_DOUBLE_EQ(d, 0.85);
  EXPECT_TRUE(formats::parse_real("-1e-3", &d));
  for (const char* bad : {"", "nan", "inf", "-inf", "0.8x", "1e999", "+1", " 1", "0x1p-1", "1,5"})
    EXPECT_FALSE(formats::parse_real(bad, &d)) << bad;
}

TEST(OperatorCommand, ValidCommands) {
  auto r = parse("setpoint 2 0.85 0.001");
  ASSERT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << r.reply;
  EXPECT_EQ(r.command.kind, loop::CommandKind::kSetpoint);
  EXPECT_EQ(r.command.index, 1);
  EXPECT_DOUBLE_EQ(r.command.value, 0.85);
  EXPECT_DOUBLE_EQ(r.command.ramp_m_s, 0.001);
  r = parse("mode all hold\r");
  ASSERT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << r.reply;
  EXPECT_EQ(r.command.kind, loop::CommandKind::kBoxMode);
  r = parse("  manual\t3   0.3 ");
  ASSERT_EQ(r.kind, runtime::OperatorRequest::Kind::kCommand) << r.reply;
  EXPECT_EQ(r.command.index, 2);
  EXPECT_EQ(parse("status").kind, runtime::OperatorRequest::Kind::kStatus);
  EXPECT_EQ(parse("rearm").command.kind, loop::CommandKind::kRearm);
}

TEST(OperatorCommand, IndicesAreNeverTruncated) {
  // 65537 and friends used to act on index 1 (int16 truncation); -2^31 was undefined behaviour.
  for (const char* line : {"setpoint 65537 0.8",
                           "mode 65538 hold",
                           "manual 65539 0.3",
                           "setpoint -2147483648 0.8",
                           "setpoint 10abc 0.8",
                           "setpoint 1.9 0.8",
                           "setpoint 1099511627777 0.8",
                           "setpoint 0 0.8",
                           "setpoint 4 0.8",
                           "manual 1 0.3 extra",
                           "setpoint 1 0.8 0.001 0",
                           "setpoint 1 nan",
                           "setpoint 1 1e999",
                           "mode 1 turbo",
                           "status now",
                           "",
                           "   ",
                           "frobnicate",
                           "setpoint 1 0.8\x01",
                           "setpoint 1 9.0",
                           "manual 1 5.0",
                           "setpoint 1 0.8 0.5"}) {
    const auto r = parse(line);
    EXPECT_EQ(r.kind, runtime::OperatorRequest::Kind::kRefused) << "'" << line << "'";
    EXPECT_EQ(r.reply.rfind("refused: ", 0), 0U) << r.reply;
  }
  EXPECT_NE(parse("setpoint 65537 0.8").reply.find("POOL must be a whole number 1..3, got '65537'"),
            std::string::npos);
  EXPECT_EQ(parse(std::string(600, 'x')).kind, runtime::OperatorRequest::Kind::kRefused);
}

// Issue 20, item 12: a setpoint lies in its pool's operating band (PAC-UPC's default: the sensor range
// 0..1.5 m less a tenth at each end, [0.15, 1.35] m), for every front end: the loop's own rule
// (loop::validate_command) refuses 0 m, which only the sensor range bounded before, and the operator
// is told the band.
TEST(OperatorCommand, SetpointsLieInThePoolsOperatingBand) {
  for (const char* line :
       {"setpoint 1 0", "setpoint 1 0.0", "setpoint 2 0.1499", "setpoint 3 1.3501", "setpoint 3 1.5"}) {
    const auto r = parse(line);
    EXPECT_EQ(r.kind, runtime::OperatorRequest::Kind::kRefused) << line;
    EXPECT_NE(r.reply.find("value outside the allowed range"), std::string::npos) << r.reply;
  }
  EXPECT_NE(parse("setpoint 1 0").reply.find("pool 1's operating band is [0.15, 1.35] m"), std::string::npos)
      << parse("setpoint 1 0").reply;
  for (const char* line : {"setpoint 1 0.15", "setpoint 2 0.8", "setpoint 3 1.35"})
    EXPECT_EQ(parse(line).kind, runtime::OperatorRequest::Kind::kCommand)
        << line << ": " << parse(line).reply;
  loop::Command c;
  c.kind = loop::CommandKind::kSetpoint;
  c.index = 0;
  c.value = 0.0;
  EXPECT_EQ(loop::validate_command(c, site(), loop::LoopConfig{}), loop::CommandError::kOutOfRange);
  control::PlantModel narrow = site();
  narrow.pools[0].level_min_m = 0.7;
  narrow.pools[0].level_max_m = 0.9;
  c.value = 0.95;
  EXPECT_EQ(loop::validate_command(c, narrow, loop::LoopConfig{}), loop::CommandError::kOutOfRange);
  c.value = 0.85;
  EXPECT_EQ(loop::validate_command(c, narrow, loop::LoopConfig{}), loop::CommandError::kOk);
}

// Issue 20, item 12: a schedule is bounded (20 000 entries, 1 MiB), refused naming the file, and held
// in exactly the memory its entries need (a 12.9 MB file used to lock 70 MB); its levels lie in the
// pools' operating bands.
TEST(Schedule, BoundedInEntriesAndBytesAndInProportionInMemory) {
  std::string ok;
  for (int i = 0; i < 1000; ++i) ok += fmt::format("{},{},0.8{}\n", i * 10, 1 + i % 3, i % 10);
  const auto v = runtime::parse_schedule("s.csv", ok, site(), 0.01);
  EXPECT_EQ(v.size(), 1000U);
  EXPECT_EQ(v.capacity(), 1001U);  // the file's lines (+1 for a last line without a newline), never doubled
  std::string many;
  for (std::size_t i = 0; i <= runtime::kMaxScheduleEntries; ++i) many += fmt::format("{},1,0.8\n", i);
  ASSERT_LE(many.size(), runtime::kMaxScheduleBytes);
  try {
    (void)runtime::parse_schedule("many.csv", many, site(), 0.01);
    ADD_FAILURE() << "accepted " << runtime::kMaxScheduleEntries + 1 << " entries";
  } catch (const formats::ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("many.csv:20001: more than the 20000 entries"), std::string::npos)
        << e.what();
  }
  const std::string big(runtime::kMaxScheduleBytes + 1, '#');
  try {
    (void)runtime::parse_schedule("big.csv", big, site(), 0.01);
    ADD_FAILURE() << "accepted a schedule over the size limit";
  } catch (const formats::ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("big.csv: 1048577 bytes, more than the 1048576 bytes a schedule"),
              std::string::npos)
        << e.what();
  }
  try {
    (void)runtime::parse_schedule("band.csv", "10,1,0.80\n20,2,0.05\n", site(), 0.01);
    ADD_FAILURE() << "accepted a level outside the operating band";
  } catch (const formats::ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find(
                  "band.csv:2: level_m must lie in the sensor range [0, 1.5] and in pool 2's "
                  "operating band [0.15, 1.35]"),
              std::string::npos)
        << e.what();
  }
}

TEST(RotatingFile, RotatesBySizeAndKeepsTheNewestFiles) {
  const auto dir = std::filesystem::temp_directory_path() / "acequia_rot_test";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string p = (dir / "actions.log").string();
  runtime::RotatingFile f(p, 100, 3, "h\n");
  std::string err;
  ASSERT_TRUE(f.open(&err)) << err;
  for (int i = 0; i < 50; ++i) {
    f.append(std::string(19, 'a' + static_cast<char>(i % 26)) + "\n");
    if (i % 3 == 0) ASSERT_TRUE(f.flush());
  }
  f.close();
  EXPECT_EQ(f.written_records(), 50U);
  EXPECT_EQ(f.lost_records(), 0U);
  EXPECT_TRUE(std::filesystem::exists(p));
  EXPECT_TRUE(std::filesystem::exists(p + ".1"));
  EXPECT_TRUE(std::filesystem::exists(p + ".2"));
  EXPECT_FALSE(std::filesystem::exists(p + ".3"));
  for (const auto& q : {p, p + ".1", p + ".2"}) {
    EXPECT_LE(std::filesystem::file_size(q), 100U) << q;
    std::ifstream in(q);
    std::string first;
    std::getline(in, first);
    EXPECT_EQ(first, "h") << q;  // every file starts with the header
  }
  EXPECT_GE(f.rotations(), 10);
  std::filesystem::remove_all(dir);
}

// A full disk (here /dev/full: every write fails with ENOSPC) is never silent: every record that
// could not be written is counted as lost, each failed write counted, the error kept; and once the
// disk takes writes again, writing goes on. (Before: fwrite into stdio's buffer "succeeded" and
// fflush's error was ignored: 100 s of telemetry went missing without a word.)
TEST(RotatingFile, AFullDiskLosesNothingSilently) {
  const auto dir = std::filesystem::temp_directory_path() / "acequia_rot_full";
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string p = (dir / "telemetry.csv").string();
  std::filesystem::create_symlink("/dev/full", p);
  runtime::RotatingFile f(p, 1 << 20, 2);
  std::string err;
  ASSERT_TRUE(f.open(&err)) << err;
  for (int i = 0; i < 10; ++i) f.append("row\n");
  EXPECT_FALSE(f.flush());
  f.append("row\n");
  EXPECT_FALSE(f.flush());
  EXPECT_EQ(f.lost_records(), 11U);
  EXPECT_EQ(f.failed_writes(), 2U);
  EXPECT_EQ(f.written_records(), 0U);
  EXPECT_NE(f.last_error().find("No space left"), std::string::npos) << f.last_error();
  // The disk has room again (the file is a regular one now): the next records are written.
  f.close();
  std::filesystem::remove(p);
  f.append("row\n");
  EXPECT_TRUE(f.flush());
  EXPECT_EQ(f.written_records(), 1U);
  EXPECT_EQ(f.lost_records(), 11U);
  std::filesystem::remove_all(dir);
}

namespace {
std::vector<std::vector<std::string>> g_sent;
int fake_send(const struct iovec* iov, int n) {
  std::vector<std::string> m;
  m.reserve(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) m.emplace_back(static_cast<const char*>(iov[i].iov_base), iov[i].iov_len);
  g_sent.push_back(m);
  return 0;
}
bool has(const std::vector<std::string>& m, const std::string& f) {
  for (const auto& s : m)
    if (s == f) return true;
  return false;
}
}  // namespace

TEST(JournalSink, RealPrioritiesAndStructuredFields) {
  runtime::set_journal_send_for_tests(&fake_send);
  auto log = runtime::make_logger("debug", true);
  log->error("an error");
  log->warn("a warning");
  log->info("news");
  {
    runtime::LogFields f{{"ACEQUIA_POOL", "2"}, {"ACEQUIA_FAULT", "stuck"}};
    log->warn("pool 2: level fault latched: stuck");
    {
      runtime::LogFields g{{"ACEQUIA_POOL", "3"}};
      log->warn("inner");
    }
  }
  log->info("after");
  runtime::set_journal_send_for_tests(nullptr);
  ASSERT_EQ(g_sent.size(), 6U);
  EXPECT_TRUE(has(g_sent[0], "PRIORITY=3"));
  EXPECT_TRUE(has(g_sent[0], "MESSAGE=an error"));
  EXPECT_TRUE(has(g_sent[0], "SYSLOG_IDENTIFIER=acequia"));
  EXPECT_TRUE(has(g_sent[1], "PRIORITY=4"));
  EXPECT_TRUE(has(g_sent[2], "PRIORITY=6"));
  EXPECT_TRUE(has(g_sent[3], "ACEQUIA_POOL=2"));
  EXPECT_TRUE(has(g_sent[3], "ACEQUIA_FAULT=stuck"));
  EXPECT_TRUE(has(g_sent[4], "ACEQUIA_POOL=3"));   // the inner scope wins ...
  EXPECT_FALSE(has(g_sent[4], "ACEQUIA_POOL=2"));  // ... and the outer one is not sent twice
  EXPECT_TRUE(has(g_sent[4], "ACEQUIA_FAULT=stuck"));
  EXPECT_FALSE(has(g_sent[5], "ACEQUIA_POOL=2"));  // fields end with their scope
}

// ---- the periodic scheduler, on a fake clock ----
#include "acequia/runtime/periodic.hpp"

namespace {
std::int64_t g_now = 0;
std::vector<std::int64_t> g_slept;
std::int64_t fake_now() noexcept {
  return g_now;
}
bool fake_sleep(std::int64_t deadline) noexcept {
  g_slept.push_back(deadline);
  if (deadline > g_now) g_now = deadline;
  return true;
}
constexpr std::int64_t kMs = 1'000'000;
}  // namespace

TEST(PeriodicScheduler, AbsoluteDeadlinesMissedPeriodsSkippedWhatWasLateAndEscalation) {
  g_now = 1000 * kMs;
  g_slept.clear();
  runtime::PeriodicScheduler s(100 * kMs, 3, &fake_now, &fake_sleep);
  std::atomic<bool> stop{false};
  s.start();
  // A tick of 10 ms: on time, next deadline one period after the first.
  auto o = s.account(g_now, g_now + 10 * kMs);
  EXPECT_FALSE(o.overran);
  EXPECT_EQ(s.deadline_ns(), 1100 * kMs);
  g_now += 10 * kMs;
  ASSERT_TRUE(s.sleep_until_next(stop));
  EXPECT_EQ(g_now, 1100 * kMs);
  // Woken 30 ms late: latency counted, the deadline does not drift (absolute, not relative).
  g_now += 30 * kMs;
  o = s.account(g_now, g_now + 5 * kMs);
  EXPECT_NEAR(o.wake_latency_s, 0.030, 1e-12);
  EXPECT_FALSE(o.overran);
  EXPECT_EQ(s.deadline_ns(), 1200 * kMs);
  // A tick that takes 250 ms: an overrun of the tick itself; two periods skipped, never run back to back.
  g_now = 1200 * kMs;
  o = s.account(g_now, g_now + 250 * kMs);
  EXPECT_TRUE(o.overran);
  EXPECT_TRUE(o.late_tick);
  EXPECT_FALSE(o.late_wakeup);
  EXPECT_EQ(o.skipped, 2U);
  EXPECT_EQ(o.consecutive, 1U);
  EXPECT_EQ(s.deadline_ns(), 1500 * kMs);
  // A wake-up 150 ms late with a short tick: the wake-up was late.
  g_now = 1650 * kMs;
  o = s.account(g_now, g_now + 1 * kMs);
  EXPECT_TRUE(o.overran);
  EXPECT_TRUE(o.late_wakeup);
  EXPECT_FALSE(o.late_tick);
  EXPECT_EQ(o.consecutive, 2U);
  EXPECT_FALSE(o.escalate);
  // The third in a row escalates; an on-time tick resets the count.
  g_now = s.deadline_ns() + 120 * kMs;
  o = s.account(g_now, g_now + 1 * kMs);
  EXPECT_TRUE(o.escalate);
  EXPECT_EQ(o.consecutive, 3U);
  g_now = s.deadline_ns();
  o = s.account(g_now, g_now + 1 * kMs);
  EXPECT_FALSE(o.overran);
  EXPECT_EQ(o.consecutive, 0U);
  EXPECT_FALSE(o.escalate);
}

TEST(PeriodicScheduler, ClockStepsForwardSkipAndBackwardReanchors) {
  g_now = 0;
  runtime::PeriodicScheduler s(100 * kMs, 3, &fake_now, &fake_sleep);
  s.start();
  (void)s.account(0, 1 * kMs);  // deadline 100 ms
  // The clock jumps an hour ahead (a suspended machine): one overrun, 36 000 periods skipped, and
  // the next deadline lies in the future again, not an hour of back-to-back ticks.
  g_now = 3600'000 * kMs + 100 * kMs;
  auto o = s.account(g_now, g_now + 1 * kMs);
  EXPECT_TRUE(o.overran);
  EXPECT_TRUE(o.late_wakeup);
  EXPECT_GE(o.skipped, 35999U);
  EXPECT_GT(s.deadline_ns(), g_now);
  EXPECT_LE(s.deadline_ns(), g_now + 100 * kMs + 1 * kMs);
  // A clock that reads earlier than a period before the deadline: re-anchored at now + period.
  const std::int64_t back = 1000 * kMs;
  o = s.account(back, back + 1 * kMs);
  EXPECT_FALSE(o.overran);
  EXPECT_EQ(s.deadline_ns(), back + 101 * kMs);
}

// ---- status tells the truth about a latched level fault (issue 10) ----
#include "acequia/formats/gains_file.hpp"
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/supervisor.hpp"
#include "acequia/runtime/status_text.hpp"
#include "acequia/sim_hal/sim_canal.hpp"

TEST(StatusText, ALatchedFaultSaysWhetherItsCauseIsGone) {
  const control::PlantModel& site = ::site();
  const auto gains = formats::load_gains(std::string(ACEQUIA_SITE_DIR) + "/gains.toml", site);
  std::vector<sim_hal::PlantEvent> ev(2);
  ev[0].t_s = 20.0;
  ev[0].kind = sim_hal::EventKind::kSensorNan;
  ev[0].index = 1;
  ev[1].t_s = 60.0;
  ev[1].kind = sim_hal::EventKind::kSensorOk;
  ev[1].index = 1;
  sim_hal::SimCanal sim;
  std::string err;
  ASSERT_TRUE(sim.configure(site, {}, ev, &err)) << err;
  loop::ControlLoop lp;
  ASSERT_TRUE(lp.init(site, *gains, sim, loop::LoopConfig{}, &err)) << err;
  ASSERT_TRUE(lp.start(sim.time_ns(), &err)) << err;
  auto run_until = [&](double t_s) {
    while (sim.time_s() < t_s - 1e-9) {
      lp.tick(sim.time_ns());
      for (int k = 0; k < 10; ++k) sim.advance();
    }
  };
  run_until(45.0);  // NaN for 25 s: latched, and still there
  const loop::PoolSnapshot& p2 = lp.snapshot().pools[1];
  ASSERT_NE(p2.faults, 0);
  EXPECT_FALSE(p2.cause_gone);
  std::string st = runtime::format_status(lp.snapshot(), site);
  EXPECT_NE(st.find("(active: not-finite)"), std::string::npos) << st;
  EXPECT_EQ(st.find("cause gone"), std::string::npos) << st;
  EXPECT_NE(st.find("quality BAD"), std::string::npos) << st;
  run_until(90.0);  // the sensor is back: still latched, but the status says a re-arm clears it
  ASSERT_NE(lp.snapshot().pools[1].faults, 0);
  EXPECT_TRUE(lp.snapshot().pools[1].cause_gone);
  st = runtime::format_status(lp.snapshot(), site);
  EXPECT_NE(st.find("(cause gone: re-arm to clear)"), std::string::npos) << st;
  EXPECT_EQ(st.find("(active:"), std::string::npos) << st;
  loop::Command c;
  c.kind = loop::CommandKind::kRearm;
  c.id = 7;
  ASSERT_TRUE(lp.submit(c));
  run_until(100.0);
  loop::CommandResult r;
  ASSERT_TRUE(loop::find_command_result(lp.snapshot(), 7, &r));
  EXPECT_EQ(r.error, loop::CommandError::kOk);
  EXPECT_EQ(lp.snapshot().pools[1].faults, 0);
}

TEST(Supervision, AValueBeyondTheSensorRangeIsOutOfRangeNotDeviceBad) {
  const control::PlantModel& site = ::site();
  loop::Supervisor sup;
  sup.init(site, loop::SupervisorConfig{});
  hal::InputFrame in{};
  for (int p = 0; p < site.n_pools; ++p) {
    in.levels[static_cast<std::size_t>(p)] = {0.80, 0, 1, hal::Quality::kGood};
  }
  for (int g = 0; g < site.n_gates; ++g) in.gates[static_cast<std::size_t>(g)].opening_m = 0.30;
  sup.start(in, 0);
  const double beyond = site.pools[0].sensor_max_m + 0.2;
  loop::LevelExpectation ex;
  // The device flags its reading (range bit: quality bad) and the value is beyond the sensor's maximum.
  for (int k = 1; k <= 10; ++k) {
    const std::int64_t now = k * 1'000'000'000LL;
    hal::LevelSample s{beyond, now, static_cast<std::uint32_t>(1 + k), hal::Quality::kBad};
    EXPECT_FALSE(sup.check_level(0, s, now, ex));
  }
  const loop::LevelState& st = sup.level(0);
  EXPECT_NE(st.latched & loop::kLvlRange, 0) << runtime::level_faults_text(st.latched);
  EXPECT_EQ(st.latched & loop::kLvlQuality, 0) << runtime::level_faults_text(st.latched);
  EXPECT_EQ(runtime::level_faults_text(st.latched), "out-of-range");
}

// Every executable's main() runs through guarded_main: an exception nothing caught is named on stderr
// and ends the program with 70 (EX_SOFTWARE) instead of an abort; a normal exit code passes through.
TEST(GuardedMain, AnEscapedExceptionIsNamedAndExitsWithSeventy) {
  testing::internal::CaptureStderr();
  const int rc = guarded_main("acequia-x", []() -> int { throw std::runtime_error("boom"); });
  const std::string err = testing::internal::GetCapturedStderr();
  EXPECT_EQ(rc, kExitInternalError);
  EXPECT_EQ(kExitInternalError, 70);
  EXPECT_NE(err.find("acequia-x: internal error: boom"), std::string::npos) << err;
  testing::internal::CaptureStderr();
  EXPECT_EQ(guarded_main("acequia-x", []() -> int { throw 42; }), 70);
  EXPECT_NE(testing::internal::GetCapturedStderr().find("unknown exception"), std::string::npos);
  EXPECT_EQ(guarded_main("acequia-x", [] { return 3; }), 3);
}

// The logger looks at the links once a second. A link seen down is logged down and then back with
// how long; one lost and reconnected between two looks (the bench's rig restarted at once) is
// logged down and back as well, from its outage counter, never left silent.
#include "acequia/runtime/logger.hpp"

TEST(LinkWatch, AnOutageShorterThanTheLookIsStillLogged) {
  runtime::LinkWatch w;
  const auto link = [](bool up, std::uint64_t outages, double last_s) {
    hal::DeviceDiagnostic d;
    d.device = "link tcp:127.0.0.1:502";
    d.quality = up ? hal::Quality::kGood : hal::Quality::kBad;
    d.detail = up ? "connected" : "DOWN";
    d.link = true;
    d.outages = outages;
    d.last_outage_s = last_s;
    return std::vector<hal::DeviceDiagnostic>{d};
  };
  const std::int64_t s = 1'000'000'000;
  EXPECT_TRUE(w.look(link(true, 0, -1.0), 1 * s).empty()) << "up from the start: nothing to say";
  // Seen down, then back: one line each, the second with the time between the looks.
  auto l = w.look(link(false, 1, -1.0), 2 * s);
  ASSERT_EQ(l.size(), 1u);
  EXPECT_TRUE(l[0].error);
  EXPECT_EQ(l[0].text, "field link tcp:127.0.0.1:502 is DOWN: DOWN");
  EXPECT_EQ(l[0].device, "link tcp:127.0.0.1:502");
  EXPECT_TRUE(w.look(link(false, 1, -1.0), 3 * s).empty()) << "still down: said once";
  l = w.look(link(true, 1, 2.5), 5 * s);
  ASSERT_EQ(l.size(), 1u);
  EXPECT_FALSE(l[0].error);
  EXPECT_EQ(l[0].text, "field link tcp:127.0.0.1:502 is back after 3.0 s: connected");
  // Lost and back between two looks: down (error) and back, with the backend's outage length.
  l = w.look(link(true, 2, 0.4), 6 * s);
  ASSERT_EQ(l.size(), 2u);
  EXPECT_TRUE(l[0].error);
  EXPECT_NE(l[0].text.find("is DOWN: lost 1 time since the last look"), std::string::npos) << l[0].text;
  EXPECT_FALSE(l[1].error);
  EXPECT_EQ(l[1].text, "field link tcp:127.0.0.1:502 is back after 0.4 s: connected");
  EXPECT_TRUE(w.look(link(true, 2, 0.4), 7 * s).empty()) << "nothing new: nothing said";
  // Several between two looks, length unknown (a CAN bus-off): still said.
  l = w.look(link(true, 5, -1.0), 8 * s);
  ASSERT_EQ(l.size(), 2u);
  EXPECT_NE(l[0].text.find("lost 3 times"), std::string::npos) << l[0].text;
  EXPECT_NE(l[1].text.find("is back (after less than a second)"), std::string::npos) << l[1].text;
  // Devices that are not links are never reported here.
  auto dev = link(false, 9, -1.0);
  dev[0].link = false;
  EXPECT_TRUE(w.look(dev, 9 * s).empty());
}

// ---- Seqlock readers that may wait (the non-RT threads) ------------------------------------------
#include <array>
#include <chrono>
#include <thread>

#include "acequia/hal/seqlock.hpp"

namespace {
struct BigValue {
  std::array<double, 512> v{};
};
// A writer preempted in the middle of a publish: the sequence is left odd until it runs again.
struct HeldSeqlock : acequia::hal::Seqlock<BigValue> {
  void hold_open() { seq_.store(seq_.load() + 1); }
  void let_go() { seq_.store(seq_.load() + 1); }
};
}  // namespace

// Found by the load test (issue 20): under two CPU hogs a running controller answered `status`
// with "error: no snapshot yet", because read() gave up within its 64 tries while the loop sat
// preempted in the middle of a publish. The non-RT readers now use read_waiting.
TEST(SeqlockReader, AWriterHeldMidPublishMakesReadGiveUpAndReadWaitingWait) {
  HeldSeqlock q;
  BigValue b;
  b.v[0] = 1.0;
  b.v[511] = 2.0;
  q.publish(b);
  q.hold_open();
  BigValue out;
  EXPECT_FALSE(q.read(&out));  // what the operator socket did before
  std::thread writer([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    q.let_go();
  });
  EXPECT_TRUE(q.read_waiting(&out, std::chrono::seconds(10)));
  writer.join();
  EXPECT_EQ(out.v[0], 1.0);
  EXPECT_EQ(out.v[511], 2.0);
}

TEST(SeqlockReader, NothingPublishedIsNotASnapshot) {
  acequia::hal::Seqlock<BigValue> q;
  BigValue out;
  EXPECT_FALSE(q.published());
  EXPECT_FALSE(q.read_waiting(&out, std::chrono::milliseconds(1)));
  q.publish(out);
  EXPECT_TRUE(q.published());
  EXPECT_TRUE(q.read_waiting(&out, std::chrono::milliseconds(1)));
}
