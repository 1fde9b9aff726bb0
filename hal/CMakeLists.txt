add_library(acequia_hal src/codec.cpp)
target_include_directories(acequia_hal PUBLIC include)
target_link_libraries(acequia_hal PUBLIC acequia_control PRIVATE acequia_warnings)
