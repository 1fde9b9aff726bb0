# firmware/: the box. Link boundaries (docs/ARCHITECTURE.md, "Parts and dependencies"):
#  acequia_loop     the control loop and the supervisor -- runtime (no files, no simulator)
#  acequia_runtime  the box configuration, the services, the persisted state -- the firmware
# The deployed firmware links the runtime law, the HAL, the loop and the runtime, never the
# designer, the identifier, NLopt or a simulator (tests/link_boundary.py).
find_package(PkgConfig REQUIRED)
pkg_check_modules(SYSTEMD REQUIRED IMPORTED_TARGET libsystemd)
pkg_check_modules(MODBUS REQUIRED IMPORTED_TARGET libmodbus)
find_package(Threads REQUIRED)

add_library(acequia_loop loop/src/control_loop.cpp loop/src/supervisor.cpp loop/src/virtual_time.cpp)
target_include_directories(acequia_loop PUBLIC loop/include)
target_link_libraries(acequia_loop PUBLIC acequia_control acequia_hal PRIVATE fmt::fmt acequia_warnings)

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
target_link_libraries(acequia_runtime PUBLIC acequia_loop acequia_formats acequia_device_profiles
  spdlog::spdlog PkgConfig::SYSTEMD Threads::Threads PRIVATE fmt::fmt PkgConfig::MODBUS acequia_warnings)

# The application: the HAL through its lifecycle, the loop, the services, shutdown; the command line
# shared by the field binary and acequia-sitl.
add_library(acequia_application app/src/application.cpp app/src/restore.cpp app/src/summary.cpp app/src/cli.cpp)
target_include_directories(acequia_application PUBLIC app/include)
target_link_libraries(acequia_application PUBLIC acequia_runtime PRIVATE CLI11::CLI11 fmt::fmt acequia_warnings)

# The field firmware: the field HAL only, no simulator (tests/link_boundary.py).
add_executable(acequia apps/acequia.cpp)
target_link_libraries(acequia PRIVATE acequia_app acequia_application acequia_warnings)

# acequia-sitl: the same firmware with the simulated canal as one more HAL backend (software in the
# loop: the demo, the end-to-end tests, commissioning rehearsals).
add_library(acequia_sitl_backend sitl/src/sim_backend.cpp)
target_include_directories(acequia_sitl_backend PUBLIC sitl/include)
target_link_libraries(acequia_sitl_backend PUBLIC acequia_runtime acequia_sim_files PRIVATE fmt::fmt acequia_warnings)
add_executable(acequia-sitl sitl/acequia_sitl.cpp)
target_link_libraries(acequia-sitl PRIVATE acequia_app acequia_application acequia_sitl_backend acequia_warnings)
install(TARGETS acequia-sitl RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
add_executable(acequiactl apps/acequiactl.cpp)
target_link_libraries(acequiactl PRIVATE acequia_app CLI11::CLI11 fmt::fmt acequia_warnings)
install(TARGETS acequia acequiactl RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
