# tests/c - host-built unit tests of the control core (firmware/core), one executable per module.
# Built from firmware/CMakeLists.txt (MFLC_BUILD_TESTS, posix port; MFLC_SANITIZE=ON for ASan+UBSan).
# Each prints "N passed, N failed" last and exits non-zero on any failure.
set(MFLC_CORE_TESTS
    test_fixp
    test_crc32
    test_pd
    test_discretise
    test_policy
    test_qtable
    test_control
    test_failsafe
)
find_library(MFLC_LIBM m)
foreach(t ${MFLC_CORE_TESTS})
    add_executable(${t} ${t}.c)
    target_include_directories(${t} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
    # tests may use M_PI and long double maths from the C library
    target_compile_definitions(${t} PRIVATE _DEFAULT_SOURCE)
    target_link_libraries(${t} PRIVATE mflc_core)
    if(MFLC_LIBM)
        target_link_libraries(${t} PRIVATE ${MFLC_LIBM})
    endif()
    add_test(NAME core_${t} COMMAND ${t})
endforeach()

# Protocol codec tests live in tests/c/proto (owned with firmware/core/proto).
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/proto/CMakeLists.txt)
    if(NOT DEFINED MFLC_FIRMWARE_DIR)
        get_filename_component(MFLC_FIRMWARE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../../firmware ABSOLUTE)
    endif()
    if(NOT DEFINED MFLC_REPO_DIR)
        get_filename_component(MFLC_REPO_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../.. ABSOLUTE)
    endif()
    add_subdirectory(proto)
endif()
