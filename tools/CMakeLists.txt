# tools/: the offline tools a control engineer runs beside the canal's box, never on it: the
# designer, the identifier and the scenario runner. Each folder holds a tool and the code only it
# needs; the maths they share is in control/offline, the files in formats/.
add_subdirectory(sim)

add_executable(acequia-design design/acequia_design.cpp)
target_link_libraries(acequia-design PRIVATE acequia_app acequia_design_files CLI11::CLI11 fmt::fmt acequia_warnings)

# Offline identification from step tests (links no loop code).
add_executable(acequia-identify identify/acequia_identify.cpp)
target_link_libraries(acequia-identify PRIVATE acequia_app acequia_identify acequia_formats CLI11::CLI11 fmt::fmt
  acequia_warnings)

install(TARGETS acequia-design acequia-identify RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
