# Test, bench and fuzz programs stay in their own build folder (build/fuzz/); the product's programs are in build/bin/.
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
# libFuzzer harnesses (the fuzz preset: clang, ASan + UBSan, coverage on all project code).
# fuzz/README.md: what each harness drives, how to run it, the seed corpora in fuzz/corpus/<name>/.
# Each harness is also registered as a ctest that runs it over its seed corpus (label "fuzz");
# scripts/sanitize.sh runs each one for a fixed time besides.
set(ACEQUIA_FUZZERS site box gains gains_body state schedule operator modbus modbus_reply modbus_respond can scada)
foreach(name ${ACEQUIA_FUZZERS})
  add_executable(fuzz_${name} fuzz_${name}.cpp)
  target_link_libraries(fuzz_${name} PRIVATE acequia_runtime acequia_sitl_backend acequia_warnings)
  target_compile_definitions(fuzz_${name} PRIVATE ACEQUIA_SITE_DIR="${CMAKE_SOURCE_DIR}/deploy/sites/pac-upc"
                                                 ACEQUIA_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
  target_link_options(fuzz_${name} PRIVATE -fsanitize=fuzzer)
  if(ACEQUIA_BUILD_TESTS)
    add_test(NAME fuzz_${name}_corpus COMMAND fuzz_${name} -runs=0 ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${name})
    set_tests_properties(fuzz_${name}_corpus PROPERTIES LABELS "fuzz" PASS_REGULAR_EXPRESSION "Done [0-9]+ runs")
  endif()
endforeach()

