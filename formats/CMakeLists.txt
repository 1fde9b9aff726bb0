# formats/: every file acequia reads or writes besides its own box configuration and state (those
# are the firmware's: firmware/runtime): strict TOML readers with descriptor tables (unknown keys,
# types, ranges, messages naming file and key), the one atomic writer, the model hash. Below every
# program that reads them; above the types they fill (control/, hal/, sim_hal/). Start-up only;
# ConfigError on bad input. One library per audience, so the field firmware links no simulator
# file reader and no designer settings.
pkg_check_modules(LIBMD REQUIRED IMPORTED_TARGET libmd)

# Everyone: TOML helpers, parameter tables, atomic writes, the site and gains files (sha256: libmd).
add_library(acequia_formats src/toml_util.cpp src/params.cpp src/atomic_file.cpp src/site.cpp src/gains_file.cpp)
target_include_directories(acequia_formats PUBLIC include)
target_link_libraries(acequia_formats PUBLIC acequia_control PkgConfig::TOMLPP
  PRIVATE fmt::fmt PkgConfig::LIBMD acequia_warnings)

# Device profiles (register maps of sensors and actuators): the firmware's field HAL and the rig.
add_library(acequia_device_profiles src/device_profile_file.cpp)
target_link_libraries(acequia_device_profiles PUBLIC acequia_formats acequia_hal PRIVATE fmt::fmt acequia_warnings)

# The controller-design settings file: the offline designer's (acequia-design).
add_library(acequia_design_files src/design_file.cpp)
target_link_libraries(acequia_design_files PUBLIC acequia_formats acequia_design PRIVATE fmt::fmt acequia_warnings)

# The simulated canal's files: scenarios, the hydraulics file, and make_sim_canal() (a PlantSpec's
# hydraulics loaded, the plant built behind SimCanal): acequia-sim, acequia-sitl, the rig, tests.
add_library(acequia_sim_files src/scenario.cpp src/hydraulics_file.cpp src/sim_setup.cpp)
target_link_libraries(acequia_sim_files PUBLIC acequia_formats acequia_sim_hal PRIVATE fmt::fmt acequia_warnings)
