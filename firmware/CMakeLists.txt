add_library(acequia_config config/src/toml_util.cpp config/src/site.cpp config/src/gains_file.cpp)
target_include_directories(acequia_config PUBLIC config/include)
target_link_libraries(acequia_config PUBLIC acequia_control acequia_design acequia_sim_hal PkgConfig::TOMLPP
  PRIVATE fmt::fmt OpenSSL::Crypto acequia_warnings)

add_library(acequia_loop loop/src/control_loop.cpp loop/src/supervisor.cpp loop/src/sim_runner.cpp)
target_include_directories(acequia_loop PUBLIC loop/include)
target_link_libraries(acequia_loop PUBLIC acequia_control acequia_hal acequia_sim_hal acequia_config
  PRIVATE fmt::fmt acequia_warnings)

add_executable(acequia-design apps/acequia_design.cpp)
target_link_libraries(acequia-design PRIVATE acequia_design acequia_config CLI11::CLI11 fmt::fmt acequia_warnings)

add_executable(acequia-sim apps/acequia_sim.cpp)
target_link_libraries(acequia-sim PRIVATE acequia_loop acequia_config CLI11::CLI11 fmt::fmt acequia_warnings)

# Offline identification from step tests (not part of the firmware; links no loop code).
add_executable(acequia-identify apps/acequia_identify.cpp)
target_link_libraries(acequia-identify PRIVATE acequia_identify acequia_config CLI11::CLI11 fmt::fmt OpenSSL::Crypto
  acequia_warnings)

install(TARGETS acequia-design acequia-sim acequia-identify RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})

find_package(PkgConfig REQUIRED)
pkg_check_modules(SYSTEMD REQUIRED IMPORTED_TARGET libsystemd)
pkg_check_modules(MODBUS REQUIRED IMPORTED_TARGET libmodbus)
find_package(Threads REQUIRED)
add_library(acequia_runtime runtime/src/box_config.cpp runtime/src/state_file.cpp runtime/src/rt.cpp
  runtime/src/services.cpp runtime/src/schedule.cpp runtime/src/scada.cpp runtime/src/field_setup.cpp)
target_include_directories(acequia_runtime PUBLIC runtime/include)
target_link_libraries(acequia_runtime PUBLIC acequia_loop acequia_config spdlog::spdlog PkgConfig::SYSTEMD Threads::Threads
  PRIVATE fmt::fmt PkgConfig::MODBUS acequia_warnings)

add_executable(acequia apps/acequia.cpp)
target_link_libraries(acequia PRIVATE acequia_runtime CLI11::CLI11 fmt::fmt acequia_warnings)
add_executable(acequiactl apps/acequiactl.cpp)
target_link_libraries(acequiactl PRIVATE CLI11::CLI11 fmt::fmt acequia_warnings)
install(TARGETS acequia acequiactl RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
