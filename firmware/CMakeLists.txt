pkg_check_modules(LIBMD REQUIRED IMPORTED_TARGET libmd)

# Link boundaries (docs/ARCHITECTURE.md, "Parts and dependencies"):
#  acequia_site          site and gains files, strict TOML, sha256 -- everyone
#  acequia_design_files  the controller-design settings file -- offline (with acequia_design)
#  acequia_loop          the control loop and supervisor -- runtime (no files, no simulator)
#  acequia_scenario      scenario files -- the simulated canal's side (simulator, firmware's sim HAL, rig)
#  acequia_simrun        the virtual-time scenario runner -- acequia-sim, tests, benchmarks
# The deployed firmware links runtime control + HAL + loop + runtime (+ the selectable sim HAL and
# its scenario files), never the designer, the identifier or NLopt.
add_library(acequia_site config/src/toml_util.cpp config/src/params.cpp config/src/site.cpp config/src/atomic_file.cpp
  config/src/gains_file.cpp)
target_include_directories(acequia_site PUBLIC config/include)
target_link_libraries(acequia_site PUBLIC acequia_control PkgConfig::TOMLPP
  PRIVATE fmt::fmt PkgConfig::LIBMD acequia_warnings)

# Device profiles (register maps of sensors and actuators): the firmware's field HAL and the rig.
add_library(acequia_device_profiles config/src/device_profile_file.cpp)
target_link_libraries(acequia_device_profiles PUBLIC acequia_site acequia_hal PRIVATE fmt::fmt acequia_warnings)

add_library(acequia_design_files config/src/design_file.cpp)
target_link_libraries(acequia_design_files PUBLIC acequia_site acequia_design PRIVATE fmt::fmt acequia_warnings)

add_library(acequia_loop loop/src/control_loop.cpp loop/src/supervisor.cpp)
target_include_directories(acequia_loop PUBLIC loop/include)
target_link_libraries(acequia_loop PUBLIC acequia_control acequia_hal PRIVATE fmt::fmt acequia_warnings)

add_library(acequia_scenario sim/src/scenario.cpp)
target_include_directories(acequia_scenario PUBLIC sim/include)
target_link_libraries(acequia_scenario PUBLIC acequia_site acequia_sim_hal acequia_sim_plant PRIVATE fmt::fmt acequia_warnings)

add_library(acequia_simrun sim/src/runner.cpp)
target_link_libraries(acequia_simrun PUBLIC acequia_scenario acequia_loop PRIVATE acequia_qp fmt::fmt acequia_warnings)

add_executable(acequia-design apps/acequia_design.cpp)
target_link_libraries(acequia-design PRIVATE acequia_app acequia_design_files CLI11::CLI11 fmt::fmt acequia_warnings)

add_executable(acequia-sim apps/acequia_sim.cpp)
target_link_libraries(acequia-sim PRIVATE acequia_app acequia_simrun CLI11::CLI11 fmt::fmt acequia_warnings)

# Offline identification from step tests (not part of the firmware; links no loop code).
add_executable(acequia-identify apps/acequia_identify.cpp)
target_link_libraries(acequia-identify PRIVATE acequia_app acequia_identify acequia_site CLI11::CLI11 fmt::fmt
  acequia_warnings)

install(TARGETS acequia-design acequia-sim acequia-identify RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})

find_package(PkgConfig REQUIRED)
pkg_check_modules(SYSTEMD REQUIRED IMPORTED_TARGET libsystemd)
pkg_check_modules(MODBUS REQUIRED IMPORTED_TARGET libmodbus)
find_package(Threads REQUIRED)
# The firmware's non-RT side, one file per part (docs/ARCHITECTURE.md, "The firmware process").
add_library(acequia_runtime
  runtime/src/box_config.cpp
  runtime/src/field_setup.cpp
  runtime/src/state_file.cpp
  runtime/src/state_keeper.cpp
  runtime/src/rt.cpp
  runtime/src/instance_lock.cpp
  runtime/src/log.cpp
  runtime/src/logger.cpp
  runtime/src/rotating_file.cpp
  runtime/src/telemetry.cpp
  runtime/src/status_text.cpp
  runtime/src/operator_command.cpp
  runtime/src/control_server.cpp
  runtime/src/notifier.cpp
  runtime/src/schedule.cpp
  runtime/src/scada.cpp
  runtime/src/hal_factory.cpp
  runtime/src/periodic.cpp)
target_include_directories(acequia_runtime PUBLIC runtime/include)
target_link_libraries(acequia_runtime PUBLIC acequia_loop acequia_site acequia_device_profiles acequia_scenario spdlog::spdlog PkgConfig::SYSTEMD Threads::Threads
  PRIVATE fmt::fmt PkgConfig::MODBUS acequia_warnings)

add_executable(acequia apps/acequia.cpp)
target_link_libraries(acequia PRIVATE acequia_app acequia_runtime CLI11::CLI11 fmt::fmt acequia_warnings)
add_executable(acequiactl apps/acequiactl.cpp)
target_link_libraries(acequiactl PRIVATE acequia_app CLI11::CLI11 fmt::fmt acequia_warnings)
install(TARGETS acequia acequiactl RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
