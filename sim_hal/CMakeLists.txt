add_library(acequia_sim_hal src/sim_canal.cpp)
target_include_directories(acequia_sim_hal PUBLIC include)
target_link_libraries(acequia_sim_hal PUBLIC acequia_hal acequia_control PRIVATE fmt::fmt acequia_warnings)
