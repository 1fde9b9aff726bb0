#pragma once
// The loop's snapshot as every service reads it (logger, operator socket, SCADA, state keeper,
// notifier): one seqlock the loop publishes after each tick and nobody makes it wait on.
#include "acequia/loop/control_loop.hpp"
#include "acequia/loop/spsc.hpp"

namespace acequia::runtime {

using SnapshotBus = loop::Seqlock<loop::Snapshot>;

}  // namespace acequia::runtime
