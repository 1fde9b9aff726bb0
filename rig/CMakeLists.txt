# rig/: acequia-rig, the simulated bench -- an application, not a library: the simulated canal in
# real time (or k x real time) behind Modbus TCP/RTU and CAN devices, with fault injection
# (docs/RIG.md). The other end of the field HAL's buses; a test tool, not real-time code.
pkg_check_modules(MODBUS REQUIRED IMPORTED_TARGET libmodbus)
find_package(Threads REQUIRED)
add_executable(acequia-rig acequia_rig.cpp rig.cpp rig_modbus.cpp rig_can.cpp rig_control.cpp rig_devices.cpp)
target_link_libraries(acequia-rig PRIVATE acequia_app acequia_sim_files acequia_hal acequia_device_profiles
  CLI11::CLI11 fmt::fmt PkgConfig::MODBUS Threads::Threads acequia_warnings)
install(TARGETS acequia-rig RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
