pkg_check_modules(MODBUS REQUIRED IMPORTED_TARGET libmodbus)
find_package(Threads REQUIRED)
add_library(acequia_hal src/codec.cpp src/field.cpp src/modbus_io.cpp src/modbus_link.cpp src/can_bus.cpp src/thread.cpp
  src/modbus_server.cpp src/modbus_reply.cpp src/device_profile.cpp
  src/can_gates.cpp src/lifecycle.cpp)
target_include_directories(acequia_hal PUBLIC include)
target_link_libraries(acequia_hal PUBLIC acequia_control Threads::Threads PRIVATE PkgConfig::MODBUS acequia_warnings)
