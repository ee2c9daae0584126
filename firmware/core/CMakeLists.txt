# firmware/core - the portable fixed-point control core (C11, no heap, no floating point).
add_library(mflc_core STATIC
    control_d1.c
    control_d2.c
    control_d3.c
    crc32.c
    discretise.c
    failsafe.c
    fixp.c
    pd.c
    policy.c
    qtable.c
)
target_include_directories(mflc_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
set_target_properties(mflc_core PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
    target_compile_options(mflc_core PRIVATE -Wall -Wextra -Werror -Wshadow -Wconversion)
endif()

# The protocol codec (firmware/core/proto, its own library) comes with the core: whatever links
# mflc_core (the firmware images, the tests) gets mflc_proto too.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/proto/CMakeLists.txt)
    add_subdirectory(proto)
    target_link_libraries(mflc_core PUBLIC mflc_proto)
endif()
