# sim_hal/: the HAL over a simulated canal (SimCanal: gate motors, sensors, device faults) and its
# plants (the linear Eq. 10 chain, the Saint-Venant solver). No files: the plants take their
# parameters as data (formats/ reads the hydraulics and scenario files and builds the canal).
add_library(acequia_sim_hal src/sim_canal.cpp src/plant.cpp src/saint_venant.cpp src/saint_venant_assembly.cpp
  src/saint_venant_newton.cpp src/structure_laws.cpp)
target_include_directories(acequia_sim_hal PUBLIC include)
target_link_libraries(acequia_sim_hal PUBLIC acequia_hal acequia_control PRIVATE fmt::fmt acequia_warnings)
