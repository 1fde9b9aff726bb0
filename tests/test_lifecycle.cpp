// The HAL lifecycle's state guard and error transition (hal::Lifecycle): transitions out of order
// are refused and do nothing, a failed configure finalizes, a failed activate halts the gates and
// stays inactive, shutdown from active halts first, and a HAL always ends finalized.
#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "acequia/hal/lifecycle.hpp"

namespace {
using acequia::hal::Lifecycle;
using acequia::hal::LifecycleState;

class RecordingHal final : public acequia::hal::Hal {
 public:
  std::vector<std::string> calls;
  bool configure_ok = true, activate_ok = true;
  bool on_configure(std::string* err) override {
    calls.emplace_back("configure");
    if (!configure_ok) *err = "bus not found";
    return configure_ok;
  }
  bool on_activate(double, std::string* err) override {
    calls.emplace_back("activate");
    if (!activate_ok) *err = "sensor 2 silent";
    return activate_ok;
  }
  bool on_deactivate(double, std::string*) override {
    calls.emplace_back("deactivate");
    return true;
  }
  void on_shutdown() noexcept override { calls.emplace_back("shutdown"); }
  bool wait_for_gates(double, std::string*) override {
    calls.emplace_back("wait_for_gates");
    return true;
  }
  [[nodiscard]] int n_pools() const noexcept override { return 1; }
  [[nodiscard]] int n_gates() const noexcept override { return 1; }
  [[nodiscard]] acequia::hal::Status read_inputs(acequia::hal::InputFrame&) noexcept override {
    return acequia::hal::Status::kOk;
  }
  [[nodiscard]] acequia::hal::Status write_outputs(const acequia::hal::OutputFrame&) noexcept override {
    return acequia::hal::Status::kOk;
  }
  void enter_safe_state() noexcept override { calls.emplace_back("safe_state"); }
  [[nodiscard]] acequia::hal::Health health() const noexcept override { return {}; }
};
using Calls = std::vector<std::string>;
}  // namespace

TEST(Lifecycle, TheNormalOrderAndShutdownFromActiveHaltsFirst) {
  RecordingHal h;
  {
    Lifecycle lc(h);
    std::string err;
    ASSERT_TRUE(lc.configure(&err)) << err;
    EXPECT_EQ(lc.state(), LifecycleState::kInactive);
    ASSERT_TRUE(lc.activate(1.0, &err)) << err;
    EXPECT_EQ(lc.state(), LifecycleState::kActive);
  }  // destroyed while active: halted, then finalized
  EXPECT_EQ(h.calls, (Calls{"configure", "activate", "deactivate", "shutdown"}));
}

TEST(Lifecycle, TransitionsOutOfOrderAreRefusedAndDoNothing) {
  RecordingHal h;
  Lifecycle lc(h);
  std::string err;
  EXPECT_FALSE(lc.activate(1.0, &err));
  EXPECT_EQ(err, "HAL lifecycle: activate is not a transition from unconfigured");
  EXPECT_FALSE(lc.wait_for_gates(1.0, &err));
  EXPECT_FALSE(lc.deactivate(1.0, &err));
  EXPECT_TRUE(h.calls.empty());
  ASSERT_TRUE(lc.configure(&err));
  EXPECT_FALSE(lc.configure(&err));
  EXPECT_EQ(err, "HAL lifecycle: configure is not a transition from inactive");
  lc.shutdown();
  lc.shutdown();  // idempotent
  EXPECT_EQ(lc.state(), LifecycleState::kFinalized);
  EXPECT_FALSE(lc.activate(1.0, &err));
  EXPECT_EQ(h.calls, (Calls{"configure", "shutdown"}));
}

TEST(Lifecycle, AFailedConfigureFinalizesAFailedActivateHaltsAndStaysInactive) {
  RecordingHal a;
  a.configure_ok = false;
  Lifecycle la(a);
  std::string err;
  EXPECT_FALSE(la.configure(&err));
  EXPECT_EQ(err, "bus not found");
  EXPECT_EQ(la.state(), LifecycleState::kFinalized);
  EXPECT_EQ(a.calls, (Calls{"configure", "safe_state", "shutdown"}));

  RecordingHal b;
  b.activate_ok = false;
  {
    Lifecycle lb(b);
    ASSERT_TRUE(lb.configure(&err));
    EXPECT_FALSE(lb.activate(1.0, &err));
    EXPECT_EQ(err, "sensor 2 silent");
    EXPECT_EQ(lb.state(), LifecycleState::kInactive);  // the devices' diagnostics can still be read
  }
  EXPECT_EQ(b.calls, (Calls{"configure", "activate", "safe_state", "shutdown"}));
}

TEST(Lifecycle, SafeStopOfADeadControllerNeedsNoActivation) {
  RecordingHal h;
  Lifecycle lc(h);
  std::string err;
  ASSERT_TRUE(lc.configure(&err));
  EXPECT_TRUE(lc.wait_for_gates(2.0, &err));
  EXPECT_TRUE(lc.deactivate(3.0, &err));
  lc.shutdown();
  EXPECT_EQ(h.calls, (Calls{"configure", "wait_for_gates", "deactivate", "shutdown"}));
}
