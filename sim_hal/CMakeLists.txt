add_library(acequia_sim_hal src/sim_canal.cpp src/plant.cpp src/saint_venant.cpp)
target_include_directories(acequia_sim_hal PUBLIC include)
target_link_libraries(acequia_sim_hal PUBLIC acequia_hal acequia_control PRIVATE fmt::fmt acequia_warnings)

# The hydraulics file (deploy/sites/*/hydraulics.toml) for the Saint-Venant plant: a library of its
# own so the plain simulated HAL does not need the TOML reader.
add_library(acequia_hydraulics_file src/hydraulics_file.cpp)
target_include_directories(acequia_hydraulics_file PUBLIC include)
target_link_libraries(acequia_hydraulics_file PUBLIC acequia_sim_hal acequia_site PRIVATE fmt::fmt acequia_warnings)

# make_sim_canal(): the plant of a PlantSpec (its hydraulics file loaded) behind the simulated HAL, for
# acequia-sim, the firmware's simulated HAL and the rig.
add_library(acequia_sim_plant src/sim_factory.cpp)
target_link_libraries(acequia_sim_plant PUBLIC acequia_hydraulics_file PRIVATE fmt::fmt acequia_warnings)

# acequia-rig: the simulated bench (plant in real time, field devices on Modbus TCP/RTU and CAN).
pkg_check_modules(MODBUS REQUIRED IMPORTED_TARGET libmodbus)
find_package(Threads REQUIRED)
add_executable(acequia-rig rig/acequia_rig.cpp rig/rig.cpp rig/rig_modbus.cpp rig/rig_can.cpp rig/rig_control.cpp
  rig/rig_devices.cpp)
target_link_libraries(acequia-rig PRIVATE acequia_app acequia_sim_hal acequia_hal acequia_scenario acequia_device_profiles CLI11::CLI11 fmt::fmt
  PkgConfig::MODBUS Threads::Threads acequia_warnings)
install(TARGETS acequia-rig RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
